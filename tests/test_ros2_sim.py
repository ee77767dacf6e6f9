"""The reference task over ROS 2: the simulation publishes its robot, TCP, force, skeleton and
task topics by the shipped HRI topic map, `cep-supervisor ros2` judges them, and the
simulation takes the feedback back: the same episodes, tick for tick, as the in-process
supervisor on every shipped scenario. A bag the simulation writes (rosbags) replays to the
same feedback as the same episode's JSON Lines, and `--out-bag` reads back."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("mujoco")

from ros2_helpers import supervisor_node  # noqa: E402

from cep_supervisor import load_model  # noqa: E402
from cep_supervisor.adapters.ros2.topicmap import load_topic_map  # noqa: E402
from cep_supervisor.adapters.sim.agent import run_episodes  # noqa: E402
from cep_supervisor.adapters.sim.env import HriDisassemblyVectorEnv  # noqa: E402
from cep_supervisor.adapters.sim.supervision import InProcessSupervisor, state_message  # noqa: E402
from cep_supervisor.adapters.sim.worker import SCENARIOS  # noqa: E402
from cep_supervisor.cli import main as cli_main  # noqa: E402

RUNS = [(name, "expert") for name in SCENARIOS] + [("cooperative-left", "wrong-way")]


class Taped:
    """A judge that keeps what another answered, tick by tick (and the states it judged)."""

    def __init__(self, inner):
        self.inner, self.ticks, self.states = inner, [], []
        self.name = inner.name

    def judge(self, task, rows, reset):
        self.states.append(state_message(task, 0, "iiwa", reset))
        fb = self.inner.judge(task, rows, reset)
        self.ticks.append(
            (
                float(fb.reward[0]),
                bool(fb.has_reward[0]),
                int(fb.terminate[0]),
                fb.hint[0].tolist(),
                fb.correction[0].tolist(),
                fb.corrected[0].tolist(),
                fb.fired(0),
            )
        )
        return fb

    def close(self):
        self.inner.close()


def run(supervisor, scenario: str, policy: str, episodes: int = 1):
    model = load_model("hri_disassembly")
    taped = Taped(supervisor)
    env = HriDisassemblyVectorEnv(1, model=model, supervisor=taped, scenario=scenario)
    try:
        summary = run_episodes(env, policy, episodes, seed=3)
    finally:
        env.close()
    return taped, summary


def test_the_simulation_over_ros2_is_judged_tick_for_tick_as_in_process():
    from cep_supervisor.adapters.ros2.sim import Ros2Supervisor

    model = load_model("hri_disassembly")
    tmap = load_topic_map("hri_disassembly")
    with supervisor_node("--model", "hri_disassembly", "--topics", "hri_disassembly") as (p, log):
        for scenario, policy in RUNS:
            ros, ros_summary = run(Ros2Supervisor(tmap, timeout=20), scenario, policy)
            local, local_summary = run(InProcessSupervisor(model, 1), scenario, policy)
            assert len(ros.ticks) == len(local.ticks) > 50, scenario
            for k, (a, b) in enumerate(zip(ros.ticks, local.ticks, strict=True)):
                assert a == b, f"{scenario} ({policy}), tick {k}: {a} != {b}"
            assert ros_summary.episodes == local_summary.episodes
            verdicts = {e.verdict for e in local_summary.episodes}
            assert verdicts == ({"failure"} if policy == "wrong-way" else {"success"})
    assert p.returncode == 0, "\n".join(log)


def test_sim_ros2_command_against_the_node():
    """`cep-supervisor sim --ros2` and `cep-supervisor ros2`, as a user runs them."""
    with supervisor_node("--model", "hri_disassembly", "--topics", "hri_disassembly"):
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "cep_supervisor.cli",
                "sim",
                "--ros2",
                "--envs",
                "1",
                "--episodes",
                "2",
                "--scenario",
                "cooperative-right",
                "-q",
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert done.returncode == 0, done.stderr
    assert "success rate: 100.0%" in done.stdout


def test_the_simulation_takes_its_action_from_a_topic_tick_for_tick():
    """The agent as a ROS 2 node (`ActionNode`: the scripted expert answering each
    observation on /hri/observation with its action on /hri/command), the simulation taking
    its actions from that topic (`TopicPolicy`), judged by `cep-supervisor ros2`: the same
    episode, tick for tick, as the expert and the supervisor in this process."""
    from cep_supervisor.adapters.ros2.sim import ActionNode, Ros2Supervisor, TopicPolicy
    from cep_supervisor.adapters.sim.controllers import ScriptedExpert

    model = load_model("hri_disassembly")
    tmap = load_topic_map("hri_disassembly")
    with supervisor_node("--model", "hri_disassembly", "--topics", "hri_disassembly") as (p, log):
        ros = Taped(Ros2Supervisor(tmap, timeout=20))
        env = HriDisassemblyVectorEnv(1, model=model, supervisor=ros, scenario="switch-side")
        agent = ActionNode(ScriptedExpert(env.task.physics.start))
        policy = TopicPolicy(len(model.action_names), timeout=20)
        try:
            summary = run_episodes(env, policy, 1, seed=3)
        finally:
            env.close()
            policy.close()
            agent.close()
    local, local_summary = run(InProcessSupervisor(model, 1), "switch-side", "expert")
    assert len(ros.ticks) == len(local.ticks) > 50 and agent.answered == policy.ticks > 50
    assert ros.ticks == local.ticks
    assert summary.episodes == local_summary.episodes
    assert {e.verdict for e in summary.episodes} == {"success"}


def test_sim_action_topic_command_takes_an_agent_nodes_actions():
    """`cep-supervisor sim --action-topic`: every tick's action is the agent node's."""
    from cep_supervisor.adapters.ros2.sim import ActionNode

    agent = ActionNode(lambda obs: np.zeros((1, 2)), command="/hri/test_command")
    try:
        done = subprocess.run(
            [sys.executable, "-m", "cep_supervisor.cli", "sim", "--action-topic",
             "/hri/test_command", "--envs", "1", "--episodes", "1", "--scenario",
             "cooperative-right", "--timeout", "20", "-q"],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
    finally:
        agent.close()
    assert done.returncode == 0, done.stderr
    assert "/hri/test_command (ROS 2) policy" in done.stdout
    assert agent.answered > 0, done.stdout


def jsonl(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def episode_bag(tmp_path_factory):
    """Two episodes of the simulation written to a bag (rosbags, MCAP) and, state by state,
    to JSON Lines."""
    from cep_supervisor.adapters.ros2.sim import BagWriter
    from cep_supervisor.adapters.sim.physics import CONTROL_DT

    folder = tmp_path_factory.mktemp("bag")
    model = load_model("hri_disassembly")
    bag = BagWriter(
        InProcessSupervisor(model, 1),
        load_topic_map("hri_disassembly"),
        folder / "episode",
        CONTROL_DT,
    )
    taped, _ = run(bag, "switch-side", "expert", episodes=2)
    lines = folder / "episode.jsonl"
    with open(lines, "w") as fh:
        for state in taped.states:
            state = dict(state, fields={k: _listed(v) for k, v in state["fields"].items()})
            fh.write(json.dumps(state) + "\n")
    return folder


def _listed(value):
    from cep_supervisor.service import protocol as P

    arr = P.decode_native(value).astype(float)
    return (
        np.where(np.isnan(arr), None, arr).tolist()
        if arr.ndim
        else (None if np.isnan(arr) else float(arr))
    )


def replay_bag(bag: str, out: str, *more: str) -> int:
    """`cep-supervisor replay BAG --topics hri_disassembly --out OUT ...`."""
    return cli_main(
        ["replay", "-q", "--model", "hri_disassembly", "--topics", "hri_disassembly", bag,
         "--out", out, *more]
    )  # fmt: skip


def test_a_bag_replays_to_the_feedback_of_the_same_episodes_json_lines(episode_bag, tmp_path):
    from rosbags.highlevel import AnyReader

    from cep_supervisor.adapters.ros2.topicmap import typestore

    folder = episode_bag
    out_jsonl, out_bag = tmp_path / "from-jsonl.jsonl", tmp_path / "from-bag.jsonl"
    assert (
        cli_main(
            [
                "replay",
                "-q",
                "--model",
                "hri_disassembly",
                str(folder / "episode.jsonl"),
                "--out",
                str(out_jsonl),
            ]
        )
        == 0
    )
    rc = replay_bag(str(folder / "episode"), str(out_bag), "--out-bag", str(tmp_path / "judged"))
    assert rc == 0
    from_jsonl, from_bag = jsonl(out_jsonl), jsonl(out_bag)
    assert len(from_bag) > 300 and {0, 1} <= {f["episode"] for f in from_bag}
    assert from_bag == from_jsonl
    # the single .mcap file of the bag replays the same
    mcap = next((folder / "episode").glob("*.mcap"))
    again = tmp_path / "from-file.jsonl"
    assert replay_bag(str(mcap), str(again)) == 0
    assert jsonl(again) == from_bag
    # --out-bag: the original topics as they were, the feedback topics beside them
    with AnyReader([tmp_path / "judged"], default_typestore=typestore()) as reader:
        topics = {c.topic for c in reader.connections}
        assert {"/iiwa/tcp_pose", "/skeleton", "/hri/task"} <= topics
        assert {
            f"/cep/{n}" for n in ("feedback", "reward", "verdict", "hint", "correction", "active")
        } <= topics
        fb = [c for c in reader.connections if c.topic == "/cep/feedback"]
        rewards = [c for c in reader.connections if c.topic == "/cep/reward"]
        got = [
            json.loads(reader.deserialize(raw, c.msgtype).data)
            for c, _, raw in reader.messages(connections=fb)
        ]
        reward = [
            reader.deserialize(raw, c.msgtype).data
            for c, _, raw in reader.messages(connections=rewards)
        ]
        with AnyReader([folder / "episode"], default_typestore=typestore()) as original:
            assert original.message_count + 6 * len(from_bag) == reader.message_count
    assert got == from_bag
    assert reward == [f["reward"] for f in from_bag]


def test_an_sqlite_bag_without_definitions_replays_the_same(episode_bag, tmp_path):
    """A SQLite bag (the storage before Iron) carries no message definitions: the standard
    set reads it."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer

    from cep_supervisor.adapters.ros2.topicmap import typestore

    target = tmp_path / "sqlite"
    with AnyReader([episode_bag / "episode"], default_typestore=typestore()) as reader:
        writer = Writer(target, version=8, storage_plugin=StoragePlugin.SQLITE3)
        writer.open()
        conns = {
            c.id: writer.add_connection(c.topic, c.msgtype, typestore=typestore())
            for c in reader.connections
        }
        for c, t, raw in reader.messages():
            writer.write(conns[c.id], t, raw)
        writer.close()
    db = next(target.glob("*.db3"))
    with sqlite3.connect(db) as con:  # no definitions in it: as rosbag2 before Iron wrote them
        if "message_definitions" in {
            r[0] for r in con.execute("select name from sqlite_master where type='table'")
        }:
            con.execute("delete from message_definitions")
    out = tmp_path / "sqlite.jsonl"
    assert replay_bag(str(target), str(out)) == 0
    expected = tmp_path / "mcap.jsonl"
    replay_bag(str(episode_bag / "episode"), str(expected))
    assert jsonl(out) == jsonl(expected)


def test_out_bag_metadata_is_rosbag2s(episode_bag, tmp_path):
    """`--out-bag` writes a rosbag2 bag whose metadata.yaml is the format's (what `ros2 bag
    info` and rosbag2's reader read: its files, storage, counts per topic, time span), and
    which rosbags' own reader opens."""
    import yaml
    from rosbags.rosbag2 import Reader

    judged = tmp_path / "judged"
    assert replay_bag(str(episode_bag / "episode"), str(tmp_path / "fb.jsonl"),
                      "--out-bag", str(judged)) == 0  # fmt: skip
    samples = len(jsonl(tmp_path / "fb.jsonl"))
    info = yaml.safe_load((judged / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] >= 5 and info["storage_identifier"] == "mcap"
    assert all((judged / name).is_file() for name in info["relative_file_paths"])
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert info["message_count"] == sum(t["message_count"] for t in topics.values())
    for name, msgtype in [("feedback", "std_msgs/msg/String"), ("reward", "std_msgs/msg/Float64"),
                          ("hint", "std_msgs/msg/Int8MultiArray")]:  # fmt: skip
        meta = topics[f"/cep/{name}"]
        assert meta["message_count"] == samples
        assert meta["topic_metadata"]["type"] == msgtype
        assert meta["topic_metadata"]["serialization_format"] == "cdr"
    assert info["duration"]["nanoseconds"] > 0
    assert info["starting_time"]["nanoseconds_since_epoch"] > 0
    with Reader(judged) as reader:
        assert reader.message_count == info["message_count"]
        assert {c.topic for c in reader.connections} == set(topics)
        assert reader.duration == info["duration"]["nanoseconds"] + 1
