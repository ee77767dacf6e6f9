"""Bags read fast, and the same (no ROS 2 process needed: rosbags' messages).

The numbers a map reads, taken straight from the serialized bytes (`cdr.TopicReader`, one
message or a topic's messages as columns), are those of the deserialised message read by the
path; what that reader does not read is left to the deserialiser. A bag's chunk of messages
formed at once (`columnar.ChunkFormer`) gives the samples and problems that taking the
messages one by one gives, on streams of every kind: gaps, stale and badly shaped messages,
episodes, synchronised samples complete or waiting, receive times, a fixed rate, the previous
value of a field, an action."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")

from test_ros2_map import MAP, MODEL, grid, header, joints, make_bag, new, point  # noqa: E402

from cep_supervisor import compile_model  # noqa: E402
from cep_supervisor.adapters.ros2 import bag as bagmod  # noqa: E402
from cep_supervisor.adapters.ros2 import columnar  # noqa: E402
from cep_supervisor.adapters.ros2.bag import BagStats, bag_samples, open_reader  # noqa: E402
from cep_supervisor.adapters.ros2.cdr import TopicReader  # noqa: E402
from cep_supervisor.adapters.ros2.former import Problems, SampleFormer  # noqa: E402
from cep_supervisor.adapters.ros2.paths import FieldProblem, compile_path, read  # noqa: E402
from cep_supervisor.adapters.ros2.topicmap import parse_topic_map, typestore  # noqa: E402

STORE = typestore()


def same(a, b) -> bool:
    if isinstance(a, FieldProblem) or isinstance(b, FieldProblem):
        return type(a) is type(b) and (a.code, a.detail) == (b.code, b.detail)
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def joint_state(t, names, position):
    m = joints(t, *position)
    m.name = list(names)
    return m


def multiarray(msgtype, values, dims, offset=0):
    m = grid(values, dims)
    if msgtype != "std_msgs/msg/Float32MultiArray":
        out = new(msgtype)
        out.layout, out.data = m.layout, np.asarray(values, dtype=out.data.dtype)
        m = out
    m.layout.data_offset = offset
    return m


def pose_array(count: int):
    m = new("geometry_msgs/msg/PoseArray")
    for k in range(count):
        p = new("geometry_msgs/msg/Pose")
        p.position.x, p.position.y, p.position.z, p.orientation.w = k, -k, 0.5 * k, 1.0 + k
        m.poses.append(p)
    return m


def joy(axes, buttons):
    m = new("sensor_msgs/msg/Joy")
    m.axes, m.buttons = np.array(axes, np.float32), np.array(buttons, np.int32)
    return m


def flag(value: bool):
    m = new("std_msgs/msg/Bool")
    m.data = value
    return m


FLOATS = "std_msgs/msg/Float32MultiArray"
CASES = [  # (type, paths, messages)
    ("geometry_msgs/msg/PointStamped", ["point", "point[0:2]", "point[1]"],
     [point(1.5, 0.1, -2.0, 3e9), point(7.25, np.nan, 0.0, 1.0)]),
    ("sensor_msgs/msg/JointState", ["position[1:4]", "position[2]", "position[*]"],
     [joint_state(1.0, ["a", "bb"], [0, 1, 2, 3]),
      joint_state(2.0, ["a", "b", "joint_three"], [5, 6, 7, 8, 9]),
      joint_state(3.0, [], [4, 5]),  # too short for [1:4]
      joint_state(4.0, ["a", "bb"], [10, 11, 12, 13])]),
    ("geometry_msgs/msg/PoseArray", ["poses[*].position", "poses[1].orientation"],
     [pose_array(3), pose_array(1), pose_array(3), pose_array(0)]),
    (FLOATS, ["data"],
     [multiarray(FLOATS, range(6), (2, 3)), multiarray(FLOATS, range(8), (2, 3), offset=2),
      multiarray(FLOATS, range(4), (2, 3)),  # too short for its layout
      multiarray(FLOATS, range(5), ()), multiarray(FLOATS, range(6), (3, 2))]),
    ("std_msgs/msg/Int16MultiArray", ["data"],
     [multiarray("std_msgs/msg/Int16MultiArray", [-3, 2, 1, 0], (4,))]),
    ("sensor_msgs/msg/Joy", ["axes[0:2]", "buttons[*]"], [joy([0.5, -1, 2], [1, 0, -7])]),
    ("std_msgs/msg/Header", [], [header(12.5), header(0.000000001)]),
    ("std_msgs/msg/Bool", ["data"], [flag(True), flag(False)]),
]  # fmt: skip


@pytest.mark.parametrize("msgtype, paths, messages", CASES, ids=[c[0] for c in CASES])
def test_numbers_read_from_the_bytes_are_those_of_the_deserialised_message(
    msgtype, paths, messages
):
    compiled = {f"p{k}": compile_path(STORE, msgtype, text) for k, text in enumerate(paths)}
    tmap = parse_topic_map(MAP)
    reader = TopicReader(STORE, msgtype, compiled, stamp=True)
    raws = [bytes(STORE.serialize_cdr(m, msgtype)) for m in messages] * 3
    groups, unread = reader.many(raws)
    assert not len(unread)
    got = {}
    for g in groups:
        for k, m in enumerate(g.rows.tolist()):
            got[m] = (g, k)
    assert sorted(got) == list(range(len(raws)))
    former = SampleFormer(tmap, compile_model(MODEL))
    for m, raw in enumerate(raws):
        want = STORE.deserialize_cdr(raw, msgtype)
        one = reader.one(raw)
        g, k = got[m]
        for name, path in compiled.items():
            try:
                expected = read(path, want)
            except FieldProblem as exc:
                expected = exc
            assert same(one.values[name], expected), (name, m)
            column = g.values[name]
            assert same(column if isinstance(column, FieldProblem) else column[k], expected)
        stamp = former.read("/other", want).stamp
        assert one.stamp == stamp and (g.stamps is None) == (stamp is None)
        if stamp is not None:
            assert g.stamps[k] == stamp


def test_what_is_not_read_from_the_bytes_is_left_to_the_deserialiser():
    msgtype = "geometry_msgs/msg/PointStamped"
    reader = TopicReader(STORE, msgtype, {"p": compile_path(STORE, msgtype, "point")})
    m = point(1.0, 1, 2, 3)
    little = bytes(STORE.serialize_cdr(m, msgtype))
    big = bytes(STORE.serialize_cdr(m, msgtype, little_endian=False))
    assert reader.one(big) is None and reader.one(little[:-8]) is None
    groups, unread = reader.many([little, big, little[:20], little])
    assert unread.tolist() == [1, 2] and [g.rows.tolist() for g in groups] == [[0, 3]]


# ------------------------------------------------------------------------------ chunks
TOPICS = {
    "/tick": "std_msgs/msg/Header",
    "/tcp": "geometry_msgs/msg/PointStamped",
    "/joints": "sensor_msgs/msg/JointState",
    "/grid": "std_msgs/msg/Float32MultiArray",
    "/reset": "std_msgs/msg/Empty",
    "/act": "geometry_msgs/msg/Vector3Stamped",
}
ACTION = """
[action]
topic = "/act"
type = "geometry_msgs/msg/Vector3Stamped"
path = "vector[0:1]"
"""
PREVIOUS = '\n[fields.tcp_prev]\nprevious = "tcp"\n'
VARIANTS = {
    "trigger": MAP + ACTION + PREVIOUS,
    "sync": MAP.replace('stamp = "header"', 'stamp = "header"\nsync = true\nsync_timeout = 0.05')
    + ACTION,
    "receive": MAP.replace('stamp = "header"', 'stamp = "receive"') + PREVIOUS,
    "rate": MAP.replace('trigger = "/tick"\ntype = "std_msgs/msg/Header"', "rate = 40.0") + ACTION,
}


def stream(seed: int, ticks: int, sync_breaks: bool, drops: float = 0.08):
    """A robot's topics, tick by tick, now and then wrong: a message missing, late, of
    another length or layout or stamp; gaps in the log times; resets."""
    rng = np.random.default_rng(seed)
    kept = 1.0 - drops
    out, ns = [], 10**9
    for k in range(ticks):
        t = 1.0 + 0.01 * k
        gap = rng.choice([10, 3, 700], p=[0.9, 0.07, 0.03])  # ms: now and then past max_age
        ns += int(gap) * 1_000_000
        if rng.random() < 0.03:
            out.append((ns, "/reset", new("std_msgs/msg/Empty")))
        stamp = t if not (sync_breaks and rng.random() < 0.04) else t - 0.01
        if rng.random() < kept:
            out.append((ns + 1, "/tcp", point(stamp, 0.1 * k, rng.normal(), 1.0)))
        if rng.random() < kept:
            n = int(rng.choice([5, 5, 5, 3]))
            names = ["j"] * int(rng.integers(0, 3))
            out.append((ns + 2, "/joints", joint_state(stamp, names, rng.normal(size=n))))
        if rng.random() < kept:
            dims = [(2, 3), (2, 3), (3, 2), (2, 4)][int(rng.integers(0, 4))]
            out.append((ns + 3, "/grid", grid(rng.normal(size=6), dims)))
        if rng.random() < kept:
            act = new("geometry_msgs/msg/Vector3Stamped")
            act.header.stamp.sec, act.header.stamp.nanosec = int(t), round((t - int(t)) * 1e9)
            act.vector.x = float(k)
            out.append((ns + 4, "/act", act))
        out.append((ns + 5, "/tick", header(t)))
    return out


def one_by_one(reader, tmap, model):
    """The reference: each message deserialised and taken by the former in its turn."""
    former = SampleFormer(tmap, model)
    period = None if tmap.rate is None else int(round(1e9 / tmap.rate))
    next_tick, out = None, []
    connections = [c for c in reader.connections if c.topic in tmap.topics()]
    for number, (c, log_time, raw) in enumerate(reader.messages(connections=connections), 1):
        if period is not None:
            next_tick = log_time if next_tick is None else next_tick
            while next_tick <= log_time:
                out.append((number, former.tick(next_tick * 1e-9), next_tick))
                next_tick += period
        msg = reader.deserialize(raw, c.msgtype)
        out += [(number, s, log_time) for s in former.message(c.topic, msg, log_time * 1e-9)]
        if tmap.sync:
            out += [(number, s, log_time) for s in former.expire(log_time * 1e-9)]
    out += [(number, s, 0) for s in former.flush()]
    return out, former.problems


def same_samples(a, b) -> bool:
    (na, sa, ta), (nb, sb, tb) = a, b
    plain = ("env", "episode", "step", "seq", "t", "reset")
    return (
        (na, ta) == (nb, tb)
        and all(getattr(sa, k) == getattr(sb, k) for k in plain)
        and list(sa.fields) == list(sb.fields)
        and all(same(sa.fields[k], sb.fields[k]) for k in sa.fields)
        and ((sa.action is None) == (sb.action is None))
        and (sa.action is None or same(sa.action, sb.action))
    )


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("seed", [1, 2])
def test_a_chunk_formed_at_once_is_the_messages_taken_one_by_one(
    tmp_path, monkeypatch, variant, seed
):
    tmap = parse_topic_map(VARIANTS[variant])
    model = compile_model(MODEL)
    # synchronised: no message missing; but for seed 2 a stamp now and then that waits
    messages = stream(seed, 260, sync_breaks=seed == 2, drops=0.0 if variant == "sync" else 0.08)
    make_bag(tmp_path / "bag", TOPICS, messages)
    monkeypatch.setattr(bagmod, "CHUNK", 97)  # chunks end anywhere: the state goes across
    formed = {"at once": 0, "one by one": 0}
    real = columnar.ChunkFormer.form

    def counted(self, chunk):
        out = real(self, chunk)
        formed["one by one" if out is None else "at once"] += 1
        return out

    monkeypatch.setattr(columnar.ChunkFormer, "form", counted)
    reader = open_reader(tmp_path / "bag")
    expected, problems = one_by_one(reader, tmap, model)
    stats = BagStats()
    mine = Problems()
    got = list(bag_samples(reader, tmap, model, stats, mine))
    reader.close()
    assert len(got) == len(expected) > 200
    for k, (a, b) in enumerate(zip(got, expected, strict=True)):
        assert same_samples(a, b), (k, a, b)
    assert dict(mine.counts) == dict(problems.counts) and mine.first == problems.first
    assert {code for _, code in problems.counts} >= {"bad_length"}
    assert formed["at once"] > 0
    if variant == "sync" and seed == 2:
        assert formed["one by one"] > 0  # some samples waited: those chunks one by one
