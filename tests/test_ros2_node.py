"""`cep-supervisor ros2` as a real rclpy node: a publisher node of the test's own sends a robot's
JointState, PoseStamped, WrenchStamped and keypoints (PoseArray); the node judges them and an
rclpy subscriber receives the feedback topics. Its answers are those of `replay` of the node's
own recording and of the in-process supervisor on the same samples; judged by a daemon over
Zenoh, the same again. Bad input (a wrong length, a topic of another type) is a counted
diagnostic and missing data for that field alone."""

from __future__ import annotations

import json
from contextlib import contextmanager

import numpy as np
import pytest

pytest.importorskip("rclpy")

from ros2_helpers import Peer, feedback_lines, supervisor_node  # noqa: E402
from zenoh_helpers import client, daemon  # noqa: E402

from cep_supervisor import Supervisor, compile_model  # noqa: E402
from cep_supervisor.cli import main as cli_main  # noqa: E402
from cep_supervisor.service import protocol as P  # noqa: E402
from cep_supervisor.service.documents import feedback_maps  # noqa: E402
from cep_supervisor.service.recording import decoded  # noqa: E402

MODEL = """
[model]
name = "arm"
dt = 0.01

[action]
names = ["dx", "dy"]
low = [-0.1, -0.1]
high = [0.1, 0.1]

[fields]
joints = [7]
tcp = [3]
force = [3]
keypoints = [17, 3]

[observations.Arm.properties]
Height = "tcp[2]"
Elbow = "joints[3]"
Push = "norm(force)"
Wrist = "joints[6]"

[observations.Human]
present = "isfinite(min_distance(keypoints, tcp))"
[observations.Human.properties]
Distance = "min_distance(keypoints, tcp)"

[steps.Reach]
instances = { a = "Arm" }
general = "a.Height > 0.0"

[situations.Working]

[[solutions]]
situation = "Working"
step = "Reach"
instances = { a = "Arm", h = "Human" }

  [[solutions.conditions]]
  name = "up"
  constraint = "a.Height > 0.3"
  reward = 1
  penalty = -1

  [[solutions.conditions]]
  name = "gentle"
  constraint = "a.Push < 5"
  penalty = -5

  [[solutions.conditions]]
  name = "apart"
  constraint = "h.Distance > 0.2"
  reward = 2

  [[solutions.conditions]]
  name = "bent"
  constraint = "a.Elbow < 1.0"
  penalty = -3
  terminate = "failure"

  [[solutions.corrections]]
  name = "lower"
  when = "a.Height > 0.4"
  for = 2
  hint = { dy = -1 }
  magnitude = { dy = 0.05 }
"""

MAP = """
[sampling]
trigger = "/joint_states"
sync = true
sync_timeout = 0.5
env = "arm1"

[episodes]
topic = "/episode"
type = "std_msgs/msg/UInt32"

[fields.joints]
topic = "/joint_states"
type = "sensor_msgs/msg/JointState"
path = "position[0:7]"
qos = "reliable"

[fields.tcp]
topic = "/tcp_pose"
type = "geometry_msgs/msg/PoseStamped"
path = "pose.position"
qos = "reliable"

[fields.force]
topic = "/wrench"
type = "geometry_msgs/msg/WrenchStamped"
path = "wrench.force"
qos = "reliable"

[fields.keypoints]
topic = "/skeleton"
type = "geometry_msgs/msg/PoseArray"
path = "poses[*].position"
qos = "reliable"
"""

FEEDBACK = ("feedback", "reward", "verdict", "hint", "correction", "active")


def tick_values(k: int) -> dict:
    """The robot at tick k: the TCP rising then falling, a push now and then, the worker
    near then far, tracked but for some keypoints."""
    z = 0.1 + 0.03 * k if k < 15 else 0.55 - 0.02 * (k - 15)
    keypoints = np.full((17, 3), 0.5) + 0.01 * np.arange(17)[:, None] + 0.02 * k
    keypoints[k % 17] = np.nan
    return {
        "joints": np.array([0.1, 0.2, 0.3, 1.5 - 0.01 * k, 0.5, 0.6, 0.7 + k]),
        "tcp": np.array([0.4, 0.01 * k, z]),
        "force": np.array([0.0, 0.0, 6.0 if k % 7 == 3 else 1.0]),
        "keypoints": keypoints,
    }


class Robot:
    """The test's robot: publishes the four topics (the JointState last), stamped."""

    def __init__(self, peer: Peer):
        from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped, WrenchStamped
        from sensor_msgs.msg import JointState
        from std_msgs.msg import UInt32

        self.peer = peer
        self.classes = (Point, Pose, PoseArray, PoseStamped, WrenchStamped, JointState)
        self.pubs = {
            "/tcp_pose": peer.publisher(PoseStamped, "/tcp_pose"),
            "/wrench": peer.publisher(WrenchStamped, "/wrench"),
            "/skeleton": peer.publisher(PoseArray, "/skeleton"),
            "/joint_states": peer.publisher(JointState, "/joint_states"),
            "/episode": peer.publisher(UInt32, "/episode"),
        }
        self.UInt32 = UInt32

    def send(self, k: int, values: dict, joints_len: int = 7) -> None:
        Point, Pose, PoseArray, PoseStamped, WrenchStamped, JointState = self.classes
        stamp = self.peer.node.get_clock().now().to_msg()
        stamp.sec, stamp.nanosec = 100 + k // 100, (k % 100) * 10_000_000
        tcp = PoseStamped()
        tcp.header.stamp = stamp
        tcp.pose.position = Point(
            x=float(values["tcp"][0]), y=float(values["tcp"][1]), z=float(values["tcp"][2])
        )
        wrench = WrenchStamped()
        wrench.header.stamp = stamp
        wrench.wrench.force.x, wrench.wrench.force.y, wrench.wrench.force.z = map(
            float, values["force"]
        )
        skeleton = PoseArray()
        skeleton.header.stamp = stamp
        skeleton.poses = [
            Pose(position=Point(x=float(a), y=float(b), z=float(c)))
            for a, b, c in values["keypoints"]
        ]
        joints = JointState()
        joints.header.stamp = stamp
        joints.name = [f"joint_{i}" for i in range(joints_len)]
        joints.position = [float(v) for v in values["joints"][:joints_len]]
        self.pubs["/tcp_pose"].publish(tcp)
        self.pubs["/wrench"].publish(wrench)
        self.pubs["/skeleton"].publish(skeleton)
        self.pubs["/joint_states"].publish(joints)


def subscribe_feedback(peer: Peer) -> dict:
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64, Float64MultiArray, Int8MultiArray, String

    types = {
        "feedback": String,
        "reward": Float64,
        "verdict": String,
        "hint": Int8MultiArray,
        "correction": Float64MultiArray,
        "active": String,
    }
    boxes = {name: peer.subscribe(cls, f"/cep/{name}") for name, cls in types.items()}
    boxes["diagnostics"] = peer.subscribe(DiagnosticArray, "/diagnostics")
    return boxes


def drive(peer: Peer, robot: Robot, boxes: dict, ticks: int, episode_at=None, bad=None) -> None:
    """Lock-step: each tick's messages, then its feedback on every topic."""
    for k in range(ticks):
        if episode_at is not None and k == episode_at:
            robot.pubs["/episode"].publish(robot.UInt32(data=1))
            peer.spin_for(0.2)  # (another topic: let it arrive before the tick's)
        values = tick_values(k)
        robot.send(k, values, joints_len=5 if bad is not None and k in bad else 7)
        peer.spin_until(
            lambda k=k: all(len(boxes[n]) > k for n in FEEDBACK), what=f"the feedback of tick {k}"
        )


def in_process(model_text: str, recording) -> list[dict]:
    """The in-process supervisor's feedback on the states the node recorded."""
    sup = Supervisor(compile_model(model_text), n_envs=1)
    out = []
    for _, msg in decoded(recording, "state"):
        s = P.parse_state(msg)
        fb = sup.step(
            {k: v[None] for k, v in s.fields.items()},
            step=[s.step],
            episode=[s.episode],
            t=[s.t],
            reset=[s.reset],
        )
        out += feedback_maps(fb, [s.seq], [s.env])
    return out


@pytest.fixture
def files(tmp_path):
    (tmp_path / "arm.toml").write_text(MODEL)
    (tmp_path / "arm.topics.toml").write_text(MAP)
    return tmp_path


@contextmanager
def robot_and_node(files, recording, *node_args):
    """The node on the arm's model and map, recording; the test's robot and feedback
    subscribers, matched with it: yields (peer, robot, boxes, proc, log)."""
    args = ["--model", str(files / "arm.toml"), "--topics", str(files / "arm.topics.toml")]
    with supervisor_node(*args, "--record", str(recording), *node_args) as (proc, log):
        peer = Peer()
        try:
            robot = Robot(peer)
            boxes = subscribe_feedback(peer)
            peer.wait_matched(list(robot.pubs.values()), "/cep/feedback")
            yield peer, robot, boxes, proc, log
        finally:
            peer.close()


def test_node_judges_a_robots_topics_as_replay_and_the_engine_do(files, tmp_path):
    recording = tmp_path / "node.mcap"
    ticks = 30
    with robot_and_node(files, recording) as (peer, robot, boxes, proc, log):
        drive(peer, robot, boxes, ticks, episode_at=20)
        peer.spin_until(lambda: boxes["diagnostics"], what="/diagnostics")
    assert proc.returncode == 0, "\n".join(log)
    live = feedback_lines(boxes["feedback"])
    assert [f["seq"] for f in live] == list(range(ticks))
    assert [f["episode"] for f in live] == [0] * 20 + [1] * 10
    assert [f["step"] for f in live] == list(range(20)) + list(range(10))
    assert {f["env"] for f in live} == {"arm1"}
    # every feedback topic says what the JSON says
    assert [m.data for m in boxes["reward"]] == [f["reward"] for f in live]
    assert [m.data for m in boxes["verdict"]] == [f["terminate"] or "" for f in live]
    assert [list(m.data) for m in boxes["hint"]] == [f["hint"] for f in live]
    assert [list(m.data) for m in boxes["correction"]] == [f["correction"] for f in live]
    assert [json.loads(m.data) for m in boxes["active"]] == [f["active"] for f in live]
    assert boxes["hint"][0].layout.dim[0].label == "action:dx,dy"
    # the judging did something: rewards and penalties, a failure, a hint
    fired = {c["condition"] for f in live for c in f["fired"]}
    assert {"up", "gentle", "apart", "bent"} <= fired
    assert any(f["terminate"] == "failure" for f in live)
    assert any(f["hint"] == [0, -1] for f in live)
    # replay of the node's own recording: the same lines
    out = tmp_path / "replayed.jsonl"
    assert cli_main(["replay", "-q", str(recording), "--out", str(out)]) == 0
    replayed = [json.loads(line) for line in out.read_text().splitlines()]
    assert replayed == live
    # the in-process supervisor on the same samples: the same answers
    assert in_process(MODEL, recording) == live
    # the recorded samples are the robot's messages, NaN kept where the tracker lost a point
    states = [P.parse_state(m) for _, m in decoded(recording, "state")]
    for k, s in enumerate(states):
        want = tick_values(k)
        for name in ("joints", "tcp", "force", "keypoints"):
            np.testing.assert_array_equal(s.fields[name], want[name])
    assert states[0].reset and states[20].reset and not states[1].reset


def test_node_forwards_to_a_daemon_over_zenoh(files, tmp_path):
    ticks = 12
    with daemon("--model", str(files / "arm.toml")) as (_, port):
        client(port).close()  # it is up
        zenoh = ("--supervisor", "zenoh", "--connect", f"tcp/127.0.0.1:{port}")
        with robot_and_node(files, tmp_path / "z.mcap", *zenoh) as (peer, robot, boxes, _, log):
            drive(peer, robot, boxes, ticks)
    assert "(zenoh)" in "\n".join(log)
    live = feedback_lines(boxes["feedback"])
    assert len(live) == ticks
    assert in_process(MODEL, tmp_path / "z.mcap") == live


def test_bad_input_is_counted_and_costs_only_its_field(files, tmp_path):
    """A JointState with 5 positions where the map reads [0:7]: joints is missing data for
    those samples alone (diagnosed once, counted); a topic published with another type than
    mapped is diagnosed; the node answers every sample and goes on."""
    from std_msgs.msg import String

    recording = tmp_path / "bad.mcap"
    bad = {4, 5, 9}
    intruder = Peer("cep_test_intruder")
    with robot_and_node(files, recording) as (peer, robot, boxes, proc, log):
        try:
            other = intruder.publisher(String, "/tcp_pose")  # another type on a mapped topic
            drive(peer, robot, boxes, 12, bad=bad)
            other.publish(String(data="not a pose"))

            def diagnosed():
                codes = {
                    kv.value
                    for arr in boxes["diagnostics"]
                    for st in arr.status
                    for kv in st.values
                    if kv.key == "code"
                }
                return {"bad_length", "wrong_type"} <= codes

            peer.spin_until(diagnosed, timeout=10, what="the diagnostics")
            last = boxes["diagnostics"][-1]
        finally:
            intruder.close()
    assert proc.returncode == 0
    live = feedback_lines(boxes["feedback"])
    assert len(live) == 12
    states = [P.parse_state(m) for _, m in decoded(recording, "state")]
    for k, s in enumerate(states):
        assert np.isnan(s.fields["joints"]).all() == (k in bad)
        np.testing.assert_array_equal(s.fields["tcp"], tick_values(k)["tcp"])  # untouched
    counts = {st.name: dict((kv.key, kv.value) for kv in st.values) for st in last.status}
    assert counts["cep_supervisor: joints"] == {"code": "bad_length", "count": "3"}
    warned = [line for line in log if "bad_length" in line]
    assert len(warned) == 1, "logged once"
    assert "position has 5 elements, the map reads [0:7]" in warned[0]
