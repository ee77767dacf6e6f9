<?xml version="1.0" encoding="UTF-8" ?>
<!-- A Fast DDS profile that keeps all DDS traffic on this machine: one UDPv4 transport on the
     loopback interface only, and Fast DDS's built-in transports (UDP on every interface,
     shared memory) off. Use it with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (docs/ros2.md):
       export FASTDDS_DEFAULT_PROFILES_FILE=$(cep-supervisor ros2 --loopback-profile)      -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>cep_loopback_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="cep_loopback_only" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>cep_loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
