"""Keeping DDS on this machine (docs/ros2.md, "Loopback only"): the environment a ROS 2
process needs before rclpy starts, so that discovery and data stay on the loopback interface.

`loopback_environment()` gives the variables; `use_loopback()` sets them in this process (the
tests, the benchmark and `cep-supervisor ros2 --loopback` call it before importing rclpy).
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

PROFILE = "fastdds_loopback.xml"


def loopback_profile() -> Path:
    """The shipped Fast DDS profile: one UDPv4 transport whitelisting 127.0.0.1, the
    built-in transports (every interface, shared memory) off."""
    return Path(str(resources.files("cep_supervisor.adapters.ros2").joinpath(PROFILE)))


def loopback_environment(domain_id: int | None = None) -> dict[str, str]:
    """The variables that keep a ROS 2 process's DDS traffic on loopback (Fast DDS)."""
    profile = str(loopback_profile())
    env = {
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        "FASTDDS_DEFAULT_PROFILES_FILE": profile,
        "FASTRTPS_DEFAULT_PROFILES_FILE": "",  # (its old name: unset, so none contradicts it)
        "ROS_LOCALHOST_ONLY": "",  # (deprecated by the discovery range; must not contradict it)
    }
    if domain_id is not None:
        if not 0 <= domain_id <= 232:
            raise ValueError(f"a ROS domain id is 0..232, got {domain_id}")
        env["ROS_DOMAIN_ID"] = str(domain_id)
    return env


def use_loopback(domain_id: int | None = None) -> dict[str, str]:
    """Set `loopback_environment()` in this process (before rclpy starts); returns it."""
    if "rclpy" in __import__("sys").modules and _rclpy_started():
        raise RuntimeError("use_loopback() comes before rclpy starts")
    env = loopback_environment(domain_id)
    for key, value in env.items():
        if value:
            os.environ[key] = value
        else:
            os.environ.pop(key, None)
    return env


def _rclpy_started() -> bool:
    import rclpy

    try:
        return rclpy.ok()
    except Exception:  # noqa: BLE001 - no context: not started
        return False
