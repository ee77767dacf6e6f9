"""`cep-supervisor ros2`: an rclpy node that forms samples from a robot's topics by a topic map,
has them judged (the engine in this process, or a supervisor daemon over Zenoh), and publishes
the feedback as ROS 2 topics (docs/ros2.md, "The node").

Published, under the map's namespace (default `/cep`), for every sample judged (`feedback`
always, the others where something subscribes to them):

| topic | type | what |
| --- | --- | --- |
| `feedback` | std_msgs/msg/String | the whole feedback as JSON: `replay`'s JSON Lines line |
| `reward` | std_msgs/msg/Float64 | the reward (0 where nothing fired) |
| `verdict` | std_msgs/msg/String | "success", "failure" or "" |
| `hint` | std_msgs/msg/Int8MultiArray | the hint per action component |
| `correction` | std_msgs/msg/Float64MultiArray | the corrected value per component (0: none) |
| `active` | std_msgs/msg/String | JSON {"situations": [...], "steps": [...]} |

and `/diagnostics` (diagnostic_msgs/msg/DiagnosticArray) for problems: a field's bad message,
a rejected sample, a topic published with another type. QoS: the feedback topics are reliable,
keep-last 100; a subscription is best effort (`sensor_data`, which matches every publisher)
unless the map asks for `reliable` (docs/ros2.md, "QoS").

The node is an agent of the wire protocol: it judges through `cep_supervisor.service.session`
(the very code `replay` runs) or `SupervisorClient`, so its answers are `replay`'s.
"""

from __future__ import annotations

import importlib
import json
import logging
import time

from cep_supervisor.lang import Model
from cep_supervisor.service import protocol as P

from .cdr import Decoded, TopicReader
from .former import Problems, SampleFormer, state_message
from .topicmap import TopicMap

log = logging.getLogger("cep_supervisor.ros2")

FEEDBACK_DEPTH = 100
SUBSCRIPTION_DEPTH = 100  # a reliable topic's messages held while the node is busy
DIAGNOSTICS = "/diagnostics"
WRONG_TYPE = "wrong_type"
REJECTED = "rejected"


def message_class(msgtype: str):
    """The rclpy class of "pkg/msg/Name" (or "pkg/srv/Name"); ImportError naming the package
    to install where it is missing."""
    package, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError):
        wheel = "ros-" + package.replace("_", "-")
        raise ImportError(
            f"the ROS 2 message type {msgtype} is not installed here: pip install {wheel} (or "
            "source the ROS 2 installation that has it)"
        ) from None


class BytesReader:
    """One topic's messages, as the node receives them (bytes), read by the map's paths:
    straight from the bytes (`cdr.TopicReader`), else deserialised by rclpy. The first
    message of each layout is read both ways and compared: a definition of the type that is
    not the installed one's (another ROS 2 release's) turns the bytes' reading off for the
    topic, with a warning, rather than reading wrong numbers."""

    def __init__(self, former, topic: str, cls):
        from .topicmap import typestore

        self.former, self.topic, self.cls = former, topic, cls
        tmap = former.tmap
        sources = former.by_topic.get(topic, [])
        msgtype = tmap.topics()[topic]
        stamp = topic == tmap.trigger or any(s.path.stamped for s in sources)
        episode = tmap.episodes.kind if topic == tmap.episodes.topic else None
        try:
            self.bytes = TopicReader(typestore(), msgtype, {s.name: s.path for s in sources},
                                     stamp=stamp, episode=episode)  # fmt: skip
        except KeyError:  # (a type only the installation knows)
            self.bytes = None
        self.checked = 0  # layouts compared with rclpy's reading

    def read(self, raw: bytes) -> Decoded:
        if self.bytes is not None:
            decoded = self.bytes.one(raw)
            if decoded is not None:
                if self.bytes.walked > self.checked:  # a new layout
                    self.checked = self.bytes.walked
                    if not _same(decoded, self._deserialised(raw)):
                        log.warning(
                            "%s: the numbers read from the bytes are not rclpy's: the "
                            "installed %s differs from the definition the map was checked "
                            "against; reading its messages through rclpy",
                            self.topic, self.cls.__name__,
                        )  # fmt: skip
                        self.bytes = None
                        return self._deserialised(raw)
                return decoded
        return self._deserialised(raw)

    def _deserialised(self, raw: bytes) -> Decoded:
        from rclpy.serialization import deserialize_message

        return self.former.read(self.topic, deserialize_message(raw, self.cls))


def _same(a: Decoded, b: Decoded) -> bool:
    import numpy as np

    from .paths import FieldProblem

    if (a.stamp, a.episode) != (b.stamp, b.episode) or a.values.keys() != b.values.keys():
        return False
    for name, x in a.values.items():
        y = b.values[name]
        if isinstance(x, FieldProblem) or isinstance(y, FieldProblem):
            if not (isinstance(x, FieldProblem) and isinstance(y, FieldProblem)):
                return False
            if (x.code, x.detail) != (y.code, y.detail):
                return False
        elif x.shape != y.shape or not np.array_equal(x, y, equal_nan=True):
            return False
    return True


class InProcessJudge:
    """The engine in this process, through the service's session (replay's own path)."""

    name = "in-process"

    def __init__(self, model: Model, backend: str | None = None):
        from cep_supervisor.engine import Supervisor
        from cep_supervisor.service.session import Session

        self.session = Session(Supervisor(model, n_envs=1, backend=backend))

    def __call__(self, sample: P.StateSample):
        from cep_supervisor.service.intake import sample_columns

        # (the sample as columns straight away: what packing it and decoding the bytes made)
        result = self.session.admit(sample_columns([sample])).results[0]
        return result.feedback, result.error

    def close(self) -> None:
        pass


class ZenohJudge:
    """A supervisor daemon over Zenoh, lock-step (`cep/<env>/evaluate`)."""

    name = "zenoh"

    def __init__(self, client, timeout: float = 1.0):
        self.client, self.timeout = client, timeout

    def __call__(self, sample: P.StateSample):
        from cep_supervisor.service.client import SupervisorError, SupervisorTimeout

        try:
            return self.client.evaluate(state_message(sample), timeout=self.timeout), None
        except SupervisorError as exc:
            return None, P.ProtocolError(exc.code or "error", exc.detail or "", sample.seq)
        except SupervisorTimeout as exc:
            return None, P.ProtocolError("timeout", str(exc), sample.seq)

    def close(self) -> None:
        self.client.close()


def qos(kind: str, depth: int = 10):
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
        qos_profile_sensor_data,
    )

    if kind == "sensor_data":
        return qos_profile_sensor_data
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


class SupervisorNode:
    """The node (see the module's docstring). `judge(sample)` returns (feedback, error)."""

    def __init__(
        self,
        model: Model,
        tmap: TopicMap,
        judge,
        *,
        record=None,
        node_name: str = "cep_supervisor",
        context=None,
    ):
        from rclpy.node import Node

        self.model, self.tmap, self.judge = model, tmap, judge
        self.problems = Problems()
        self.former = SampleFormer(tmap, model, self.problems)
        self.counters = {"samples": 0, "feedback": 0, "rejected": 0}
        classes = {t: message_class(ty) for t, ty in tmap.topics().items()}  # (before the node)
        self.node = Node(node_name, context=context)
        self.clock = self.node.get_clock()
        self.recorder = None
        if record is not None:
            self.recorder = _recorder(record, model, tmap)
        # the topics' bytes, their numbers read straight from them (docs/ros2.md,
        # "Performance"): rclpy's making a message object of each was most of the node's work
        self._subs = [
            self.node.create_subscription(
                cls, topic, self._callback(topic, cls), qos(tmap.qos_of(topic), SUBSCRIPTION_DEPTH),
                raw=True,
            )
            for topic, cls in classes.items()
        ]  # fmt: skip
        self._publishers()
        self._timers = []
        if tmap.rate is not None:
            self._timers.append(self.node.create_timer(1.0 / tmap.rate, self._tick))
        if tmap.sync:
            self._timers.append(
                self.node.create_timer(max(tmap.sync_timeout / 4, 0.001), self._expire)
            )
        self._timers.append(self.node.create_timer(1.0, self._housekeeping))
        if tmap.episodes.service:
            from std_srvs.srv import Trigger

            self._service = self.node.create_service(
                Trigger, tmap.episodes.service, self._reset_service
            )
        self._wrong_types: set[str] = set()

    # ------------------------------------------------------------------------------ set-up
    def _publishers(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64, Float64MultiArray, Int8MultiArray, String

        ns = self.tmap.namespace
        q = qos("reliable", FEEDBACK_DEPTH)
        pub = self.node.create_publisher
        self.pub_feedback = pub(String, f"{ns}/feedback", q)
        self.pub_reward = pub(Float64, f"{ns}/reward", q)
        self.pub_verdict = pub(String, f"{ns}/verdict", q)
        self.pub_hint = pub(Int8MultiArray, f"{ns}/hint", q)
        self.pub_correction = pub(Float64MultiArray, f"{ns}/correction", q)
        self.pub_active = pub(String, f"{ns}/active", q)
        self.pub_diagnostics = pub(DiagnosticArray, DIAGNOSTICS, q)
        self._msg = (String, Float64, Int8MultiArray, Float64MultiArray)
        self._hint_msg = Int8MultiArray()
        self._correction_msg = Float64MultiArray()
        from std_msgs.msg import MultiArrayDimension

        for m in (self._hint_msg, self._correction_msg):
            m.layout.dim = [
                MultiArrayDimension(
                    label="action:" + ",".join(self.model.action_names),
                    size=len(self.model.action_names),
                    stride=len(self.model.action_names),
                )
            ]

    def _callback(self, topic: str, cls):
        reader = BytesReader(self.former, topic, cls)

        def on_message(raw: bytes) -> None:
            try:
                samples = self.former.take(topic, reader.read(raw), self._now())
            except Exception as exc:  # noqa: BLE001 - a message never ends the node
                self._problem("node", "internal_error", f"{topic}: {type(exc).__name__}: {exc}")
                return
            for sample in samples:
                self._judge(sample)
            self._report_new()

        return on_message

    def _now(self) -> float:
        """The node's clock (s): ROS time, the system's unless `use_sim_time` is on."""
        if self.clock.ros_time_is_active:
            return self.clock.now().nanoseconds * 1e-9
        return time.time_ns() * 1e-9  # (what the clock says then, without its Time object)

    def _tick(self) -> None:
        self._judge(self.former.tick(self._now()))
        self._report_new()

    def _expire(self) -> None:
        for sample in self.former.expire(self._now()):
            self._judge(sample)
        self._report_new()

    def _reset_service(self, request, response):
        self.former.reset()
        response.success = True
        response.message = f"episode {self.former.episode} starts at the next sample"
        return response

    # ------------------------------------------------------------------------------ judging
    def _judge(self, sample: P.StateSample) -> None:
        self.counters["samples"] += 1
        try:
            feedback, error = self.judge(sample)
        except Exception as exc:  # noqa: BLE001 - the node goes on
            feedback, error = (
                None,
                P.ProtocolError("internal_error", f"{type(exc).__name__}: {exc}"),
            )
        if self.recorder is not None:
            self._record(sample, feedback)
        if error is not None and feedback is None:
            self.counters["rejected"] += 1
            self._problem("sample", REJECTED, f"seq {sample.seq}: {error.code}: {error.detail}")
            return
        self.counters["feedback"] += 1
        self.publish(feedback)

    def publish(self, fb: dict) -> None:
        """The feedback topics: the whole feedback first (what most readers wait for), then
        each of the others that has a subscriber. A message published to no subscriber
        reaches nobody (their durability is volatile), and making one costs as much as the
        rest of a sample's judging (docs/ros2.md, "Performance")."""
        String, Float64, _, _ = self._msg
        self.pub_feedback.publish(String(data=json.dumps(fb, separators=(",", ":"))))
        if self.pub_reward.get_subscription_count():
            self.pub_reward.publish(Float64(data=float(fb["reward"])))
        if self.pub_verdict.get_subscription_count():
            self.pub_verdict.publish(String(data=fb["terminate"] or ""))
        if self.pub_hint.get_subscription_count():
            self._hint_msg.data = [int(h) for h in fb["hint"]]
            self.pub_hint.publish(self._hint_msg)
        if self.pub_correction.get_subscription_count():
            self._correction_msg.data = [float(c) for c in fb["correction"]]
            self.pub_correction.publish(self._correction_msg)
        if self.pub_active.get_subscription_count():
            active = json.dumps(fb["active"], separators=(",", ":"))
            self.pub_active.publish(String(data=active))

    def _record(self, sample: P.StateSample, feedback) -> None:
        env = str(sample.env)
        now = time.time_ns()
        self.recorder.write(f"cep/{env}/state", P.pack(state_message(sample)), now)
        if feedback is not None:
            self.recorder.write(f"cep/{env}/feedback", P.pack(feedback), now)

    # ------------------------------------------------------------------------------ problems
    def _problem(self, name: str, code: str, detail: str) -> None:
        self.problems.note(name, code, detail)

    def _report_new(self) -> None:
        if self.problems.new:
            self.publish_diagnostics(self.problems.take_new())

    def publish_diagnostics(self, new=()) -> None:
        """/diagnostics: one status per problem kind, its count and its first detail (level
        WARN), and the node's own counters (OK)."""
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        arr = DiagnosticArray()
        arr.header.stamp = self.clock.now().to_msg()
        statuses = []
        for (name, code), count in sorted(self.problems.counts.items()):
            statuses.append(
                DiagnosticStatus(
                    level=DiagnosticStatus.WARN,
                    name=f"cep_supervisor: {name}",
                    message=f"{code}: {self.problems.first[(name, code)]}",
                    hardware_id=str(self.tmap.env),
                    values=[
                        KeyValue(key="code", value=code),
                        KeyValue(key="count", value=str(count)),
                    ],
                )
            )
        statuses.append(
            DiagnosticStatus(
                level=DiagnosticStatus.OK,
                name="cep_supervisor: node",
                message=f"{self.counters['feedback']} samples judged",
                hardware_id=str(self.tmap.env),
                values=[KeyValue(key=k, value=str(v)) for k, v in self.counters.items()],
            )
        )
        arr.status = statuses
        self.pub_diagnostics.publish(arr)

    def _housekeeping(self) -> None:
        """Once a second: a mapped topic published with another type than the map's is a
        problem (its messages never arrive), and the diagnostics are published."""
        try:
            advertised = dict(self.node.get_topic_names_and_types())
        except Exception:  # noqa: BLE001
            advertised = {}
        for topic, msgtype in self.tmap.topics().items():
            types = advertised.get(topic, [])
            other = [t for t in types if t != msgtype]
            if other and topic not in self._wrong_types:
                self._wrong_types.add(topic)
                self._problem(
                    topic, WRONG_TYPE,
                    f"{topic} is published as {', '.join(other)}; the map subscribes to it as "
                    f"{msgtype}: those messages are not received",
                )  # fmt: skip
        self.publish_diagnostics()

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        self.judge.close()
        self.node.destroy_node()


def _recorder(path, model: Model, tmap: TopicMap):
    from cep_supervisor.service.recording import MODEL_METADATA, Recorder

    recorder = Recorder(path)
    recorder.add_metadata(
        MODEL_METADATA, {"name": model.name, "sha256": model.sha256, "text": model.text}
    )
    recorder.add_metadata(TOPIC_MAP_METADATA, tmap.model_metadata())
    return recorder


TOPIC_MAP_METADATA = "cep-supervisor/ros2-topics"  # the topic map the samples were formed by


__all__ = ["InProcessJudge", "SupervisorNode", "ZenohJudge", "message_class"]
