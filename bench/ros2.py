"""ROS 2: `cep-supervisor ros2` beside a bare rclpy relay, and bag replay beside rosbags' own
reading, in one run (docs/ros2.md, "Performance").

- latency: a robot process publishes five mapped topics (JointState, PoseStamped,
  WrenchStamped, a 17-keypoint PoseArray, PointStamped; the JointState last, the trigger) at
  1 kHz for `--seconds`; the time from the trigger's publish to the feedback's arrival (the
  whole feedback, `/cep/feedback`), p50 and p99, how many were lost, and the CPU time the
  node used per sample (all its threads, DDS's among them); beside a bare rclpy
  relay node that subscribes to the same five topics and answers each trigger with one
  message (target: p50 at most 2x the relay's round trip, none lost);
- bag replay: a bag of simulated episodes (the HRI topic map: seven topics a sample) replayed
  by `replay BAG --topics` (read, deserialise, form the samples, judge, write the JSON Lines)
  beside rosbags reading and deserialising every message of the same bag (target: at least
  0.5x its rate).

Both nodes run the same executor (rclpy's EventsExecutor where there is one), DDS on loopback.

    python bench/ros2.py [--seconds 5] [--episodes 10] [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from cep_supervisor.adapters.ros2.dds import use_loopback

use_loopback(domain_id=150 + os.getpid() % 50)  # before rclpy starts; a domain of its own

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

MODEL = """
[model]
name = "arm-bench"
dt = 0.001

[action]
names = ["dx", "dy"]
low = [-0.1, -0.1]
high = [0.1, 0.1]

[fields]
joints = [7]
tcp = [3]
force = [3]
keypoints = [17, 3]
target = [2]

[observations.Arm.properties]
Height = "tcp[2]"
Elbow = "joints[3]"
Push = "norm(force)"
ToGo = "norm(target - tcp[0:2])"
TrendY = "tcp[1] - lag(tcp[1], 10)"

[observations.Human]
present = "isfinite(min_distance(keypoints, tcp))"
[observations.Human.properties]
Distance = "min_distance(keypoints, tcp)"

[steps.Reach]
instances = { a = "Arm" }
general = "a.ToGo > 0.01"

[situations.Working]
instances = { h = "Human" }
general = "h.Distance > 0.05"

[[solutions]]
situation = "Working"
step = "Reach"
instances = { a = "Arm", h = "Human" }

  [[solutions.conditions]]
  name = "gentle"
  constraint = "a.Push < 5"
  reward = 1
  penalty = -5

  [[solutions.conditions]]
  name = "apart"
  constraint = "h.Distance > 0.2"
  penalty = -50
  terminate = "failure"

  [[solutions.corrections]]
  name = "back"
  when = "a.TrendY >= 0.0"
  for = 10
  hint = { dy = -1 }
  magnitude = { dy = 0.01 }
"""

MAP = """
[sampling]
trigger = "/joint_states"
env = "arm"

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

[fields.target]
topic = "/target"
type = "geometry_msgs/msg/PointStamped"
path = "point[0:2]"
qos = "reliable"
"""

RELAY = """
import sys, rclpy
from cep_supervisor.adapters.ros2.node import message_class, qos
from cep_supervisor.adapters.ros2.commands import make_executor
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("bare_relay")
latest = {}
out = node.create_publisher(String, "/relay/feedback", qos("reliable", 100))
TOPICS = {"/joint_states": "sensor_msgs/msg/JointState",
          "/tcp_pose": "geometry_msgs/msg/PoseStamped",
          "/wrench": "geometry_msgs/msg/WrenchStamped",
          "/skeleton": "geometry_msgs/msg/PoseArray",
          "/target": "geometry_msgs/msg/PointStamped"}
def keep(topic):
    def cb(msg):
        latest[topic] = msg
        if topic == "/joint_states":
            out.publish(String(data=msg.header.frame_id))
    return cb
subs = [node.create_subscription(message_class(t), n, keep(n), qos("reliable", 10))
        for n, t in TOPICS.items()]
ex = make_executor()
ex.add_node(node)
print("judging (relay)", flush=True)
import time
until = time.monotonic() + float(sys.argv[1])  # it ends by itself, whatever becomes of the bench
try:
    while rclpy.ok() and time.monotonic() < until:  # (as the node spins: one event at a time)
        ex.spin_once(timeout_sec=0.1)
except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
    pass
"""


def start(cmd: list[str]) -> subprocess.Popen:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if "judging" in line:
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc
    raise RuntimeError(f"{cmd[:4]} did not start")


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(2)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


class Robot:
    """Publishes the five topics at a rate and times the answers on one topic."""

    def __init__(self, answer_topic: str, seq_of):
        import rclpy
        from geometry_msgs.msg import (
            Point,
            PointStamped,
            Pose,
            PoseArray,
            PoseStamped,
            WrenchStamped,
        )
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        from cep_supervisor.adapters.ros2.node import qos

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("bench_robot", context=self.context)
        q = qos("reliable", 10)
        pub = self.node.create_publisher
        self.pubs = [
            pub(PoseStamped, "/tcp_pose", q),
            pub(WrenchStamped, "/wrench", q),
            pub(PoseArray, "/skeleton", q),
            pub(PointStamped, "/target", q),
        ]
        self.trigger = pub(JointState, "/joint_states", q)
        tcp = PoseStamped()
        tcp.pose.position = Point(x=0.4, y=0.1, z=0.3)
        wrench = WrenchStamped()
        wrench.wrench.force.z = 1.0
        skeleton = PoseArray()
        skeleton.poses = [Pose(position=Point(x=0.8 + 0.01 * i, y=0.5, z=1.0)) for i in range(17)]
        target = PointStamped()
        target.point = Point(x=0.55, y=-0.25, z=0.0)
        from rclpy.serialization import serialize_message

        # serialised beforehand (publishing bytes): the harness's own work is kept small, so
        # that what is timed is the node measured
        self.msgs = [serialize_message(m) for m in (tcp, wrench, skeleton, target)]
        self.joints = JointState()
        self.joints.name = [f"j{i}" for i in range(7)]
        self.joints.position = [0.1 * i for i in range(7)]
        self._serialize = serialize_message
        self.arrived: list[tuple[bytes, float]] = []
        self.seq_of = seq_of
        self.node.create_subscription(
            String, answer_topic, self._answer, qos("reliable", 1000), raw=True
        )
        self.answer_topic = answer_topic
        # (the harness spins the single-threaded executor in a thread of its own: the same
        # for both nodes measured)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.spinner = threading.Thread(target=self._spin, daemon=True)
        self.spinner.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception as exc:  # noqa: BLE001 - shut down
            if self.context.ok():
                print(f"the harness's executor stopped: {exc!r}", file=sys.stderr)

    def _answer(self, raw: bytes) -> None:
        self.arrived.append((raw, time.perf_counter()))

    def wait_matched(self, timeout=30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() for p in [*self.pubs, self.trigger]) and (
                self.node.count_publishers(self.answer_topic)
            ):
                time.sleep(0.5)
                return
            time.sleep(0.05)
        raise RuntimeError("the node did not match the robot's topics")

    def run(self, hz: float, seconds: float, warmup: int) -> dict:
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import String

        n = int(hz * seconds) + warmup
        triggers = []
        for k in range(n):
            self.joints.header.frame_id = str(k)
            triggers.append(self._serialize(self.joints))
        sent = np.zeros(n)
        period = 1.0 / hz
        self.arrived.clear()
        t0 = time.perf_counter() + 0.05
        for k in range(n):
            due = t0 + k * period
            ahead = due - time.perf_counter()
            if ahead > 2e-4:
                time.sleep(ahead - 1e-4)
            while time.perf_counter() < due:
                pass
            for p, m in zip(self.pubs, self.msgs, strict=True):
                p.publish(m)
            sent[k] = time.perf_counter()
            self.trigger.publish(triggers[k])
        behind = time.perf_counter() - t0 - n * period
        time.sleep(1.0)
        arrived = {}
        for raw, at in list(self.arrived):
            seq = self.seq_of(deserialize_message(raw, String).data)
            arrived.setdefault(seq, at)
        got = np.array([arrived[k] - sent[k] for k in range(warmup, n) if k in arrived])
        return {
            "samples": n - warmup,
            "lost": int((n - warmup) - len(got)),
            "p50_ms": float(np.percentile(got, 50) * 1e3) if len(got) else None,
            "p99_ms": float(np.percentile(got, 99) * 1e3) if len(got) else None,
            "publisher_behind_s": round(behind, 3),
        }

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def cpu_seconds(pid: int) -> float:
    """The CPU time a process has used (user and system, all its threads), from /proc: where
    a node's time goes, whatever else runs on the machine."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def latency(folder: Path, seconds: float, hz: float) -> dict:
    (folder / "arm.toml").write_text(MODEL)
    (folder / "arm.topics.toml").write_text(MAP)
    rows = {}
    runs = {
        "bare rclpy relay": (
            [sys.executable, "-c", RELAY, str(seconds + 60)],
            "/relay/feedback",
            int,
        ),
        "cep-supervisor ros2 (compiled)": (
            [
                sys.executable,
                "-m",
                "cep_supervisor.cli",
                "ros2",
                "--model",
                str(folder / "arm.toml"),
                "--topics",
                str(folder / "arm.topics.toml"),
                "--backend",
                "compiled",
            ],
            "/cep/feedback",
            lambda text: json.loads(text)["seq"],
        ),
    }
    for name, (cmd, topic, seq_of) in runs.items():
        proc = start(cmd)
        robot = Robot(topic, seq_of)
        try:
            robot.wait_matched()
            before = cpu_seconds(proc.pid)
            rows[name] = robot.run(hz, seconds, warmup=int(hz / 2))
            used = cpu_seconds(proc.pid) - before  # (the second after the run included)
            rows[name]["cpu_ms_per_sample"] = used / (int(hz * seconds) + int(hz / 2)) * 1e3
        finally:
            robot.close()
            stop(proc)
    return rows


# ------------------------------------------------------------------------------ bags
def make_bag(folder: Path, episodes: int) -> Path:
    from cep_supervisor import load_model
    from cep_supervisor.adapters.ros2.sim import BagWriter
    from cep_supervisor.adapters.ros2.topicmap import load_topic_map
    from cep_supervisor.adapters.sim.agent import run_episodes
    from cep_supervisor.adapters.sim.env import HriDisassemblyVectorEnv
    from cep_supervisor.adapters.sim.physics import CONTROL_DT
    from cep_supervisor.adapters.sim.supervision import InProcessSupervisor

    model = load_model("hri_disassembly")
    bag = folder / "episodes"
    judge = BagWriter(
        InProcessSupervisor(model, 1, backend="numpy"),
        load_topic_map("hri_disassembly"),
        bag,
        CONTROL_DT,
    )
    env = HriDisassemblyVectorEnv(1, model=model, supervisor=judge)
    run_episodes(env, "expert", episodes, seed=1)
    env.close()
    return bag


def rosbags_read(bag: Path) -> tuple[float, int]:
    from rosbags.highlevel import AnyReader

    from cep_supervisor.adapters.ros2.topicmap import typestore

    started = time.perf_counter()
    n = 0
    with AnyReader([bag], default_typestore=typestore()) as reader:
        for c, _, raw in reader.messages():
            reader.deserialize(raw, c.msgtype)
            n += 1
    return time.perf_counter() - started, n


def replay_bag(bag: Path, out: Path, backend: str) -> tuple[float, int]:
    """`cep-supervisor replay BAG --topics`, timed whole (the compiled executor's cached
    start, about a second, included)."""
    from cep_supervisor.cli import main

    started = time.perf_counter()
    rc = main(
        [
            "replay",
            "-q",
            "--model",
            "hri_disassembly",
            "--topics",
            "hri_disassembly",
            str(bag),
            "--out",
            str(out),
            "--backend",
            backend,
        ]
    )
    seconds = time.perf_counter() - started
    assert rc == 0, rc
    return seconds, sum(1 for _ in open(out))


def bag_rates(folder: Path, episodes: int, repeats: int) -> dict:
    bag = make_bag(folder, episodes)
    replay_bag(bag, folder / "warm.jsonl", "compiled")  # the kernel compiled and cached
    runs: dict[str, list] = {"rosbags": [], "numpy": [], "compiled": []}
    for _ in range(repeats):  # interleaved: the machine's drift hits all alike
        runs["rosbags"].append(rosbags_read(bag))
        for backend in ("numpy", "compiled"):
            runs[backend].append(replay_bag(bag, folder / "fb.jsonl", backend))
    t = {k: statistics.median(s for s, _ in v) for k, v in runs.items()}
    messages, samples = runs["rosbags"][0][1], runs["numpy"][0][1]
    best = min(("numpy", "compiled"), key=t.get)
    return {
        "messages": messages,
        "samples": samples,
        "rosbags read+deserialize (messages/s)": messages / t["rosbags"],
        "replay --topics, numpy (messages/s)": messages / t["numpy"],
        "replay --topics, compiled (messages/s)": messages / t["compiled"],
        "replay --topics, numpy (samples/s)": samples / t["numpy"],
        "replay --topics, compiled (samples/s)": samples / t["compiled"],
        "ratio_numpy": t["rosbags"] / t["numpy"],
        "ratio_compiled": t["rosbags"] / t["compiled"],
        "ratio": t["rosbags"] / t[best],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds at 1 kHz per node")
    parser.add_argument("--hz", type=float, default=1000.0)
    parser.add_argument("--episodes", type=int, default=20, help="simulated episodes in the bag")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    args = parser.parse_args()
    console = Console(stderr=args.json)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        with console.status("latency at 1 kHz: the bare relay, then the node"):
            lat = latency(folder, args.seconds, args.hz)
        with console.status("bag replay beside rosbags"):
            bags = bag_rates(folder, args.episodes, args.repeats)
    relay, node = lat["bare rclpy relay"], lat["cep-supervisor ros2 (compiled)"]
    ratio = node["p50_ms"] / relay["p50_ms"] if node["p50_ms"] and relay["p50_ms"] else None
    results = {
        "latency": lat,
        "latency_p50_ratio": ratio,
        "latency_target_met": bool(ratio is not None and ratio <= 2.0 and node["lost"] == 0),
        "bag": bags,
        "bag_target_met": bags["ratio"] >= 0.5,
    }
    if args.json:
        print(json.dumps(results, indent=1))
        return
    table = Table(title=f"ROS 2 at {args.hz:g} Hz, five mapped topics, {args.seconds:g} s each")
    for col in ("what", "samples", "lost", "p50 ms", "p99 ms", "CPU ms/sample"):
        table.add_column(col, justify="left" if col == "what" else "right")
    for name, row in lat.items():
        shown = [f"{row[k]:.3f}" if row[k] is not None else "-"
                 for k in ("p50_ms", "p99_ms", "cpu_ms_per_sample")]  # fmt: skip
        table.add_row(name, str(row["samples"]), str(row["lost"]), *shown)
    console.print(table)
    console.print(
        f"p50 ratio {ratio or float('nan'):.2f}x the relay (target at most 2x, none lost): "
        f"{'met' if results['latency_target_met'] else 'not met'}"
    )
    t2 = Table(title=f"bag replay: {bags['messages']} messages, {bags['samples']} samples")
    t2.add_column("what")
    t2.add_column("messages/s", justify="right")
    t2.add_row(
        "rosbags read + deserialize", f"{bags['rosbags read+deserialize (messages/s)']:,.0f}"
    )
    for backend in ("numpy", "compiled"):
        rate = bags[f"replay --topics, {backend} (messages/s)"]
        t2.add_row(f"replay --topics, {backend} (judged, JSON Lines)", f"{rate:,.0f}")
    console.print(t2)
    console.print(
        f"ratio {bags['ratio']:.2f}x rosbags' rate (target at least 0.5x): "
        f"{'met' if results['bag_target_met'] else 'not met'}"
    )


if __name__ == "__main__":
    main()
