"""The topic map and the sample-forming rule (no ROS 2 process needed: rosbags' messages).

`check MODEL --topics MAP` reports a map's problems with line and column as model errors are;
samples are formed at a trigger or a rate, with each field's latest value, missing data past
`max_age`, header or receive time, episodes from a topic; a bad message costs its own field
alone, counted, logged once; bags that cannot be replayed are told before anything is."""

from __future__ import annotations

import logging

import numpy as np
import pytest

pytest.importorskip("rosbags")

from cep_supervisor import compile_model  # noqa: E402
from cep_supervisor.adapters.ros2.former import SampleFormer  # noqa: E402
from cep_supervisor.adapters.ros2.publish import rosbags_factory  # noqa: E402
from cep_supervisor.adapters.ros2.topicmap import parse_topic_map, typestore  # noqa: E402
from cep_supervisor.cli import main as cli_main  # noqa: E402

MODEL = """
[model]
name = "m"
dt = 0.1

[action]
names = ["u"]
low = [-1.0]
high = [1.0]

[fields]
tcp = [3]
joints = [3]
grid = [2, 3]

[observations.O.properties]
Z = "tcp[2]"
J = "joints[0]"
G = "grid[1, 2]"

[steps.S]
[situations.A]

[[solutions]]
situation = "A"
step = "S"
instances = { o = "O" }

  [[solutions.conditions]]
  name = "up"
  constraint = "o.Z > 0 AND o.J > -100 AND o.G > -100"
  reward = 1
"""

MAP = """
[sampling]
trigger = "/tick"
type = "std_msgs/msg/Header"
stamp = "header"

[episodes]
topic = "/reset"
type = "std_msgs/msg/Empty"

[fields.tcp]
topic = "/tcp"
type = "geometry_msgs/msg/PointStamped"
path = "point"
max_age = 0.5

[fields.joints]
topic = "/joints"
type = "sensor_msgs/msg/JointState"
path = "position[1:4]"

[fields.grid]
topic = "/grid"
type = "std_msgs/msg/Float32MultiArray"
path = "data"
"""

new = rosbags_factory()


def msg(msgtype: str, t: float | None = None, **values):
    m = new(msgtype)
    for key, value in values.items():
        target, _, attr = key.rpartition("__")
        obj = m
        for part in target.split("__") if target else []:
            obj = getattr(obj, part)
        setattr(obj, attr or key, value)
    if t is not None:
        obj = m if hasattr(m, "header") else None
        stamp = (obj.header if obj is not None else m).stamp
        stamp.sec, stamp.nanosec = int(t), int(round((t - int(t)) * 1e9))
    return m


def header(t: float):
    h = new("std_msgs/msg/Header")
    h.stamp.sec, h.stamp.nanosec = int(t), int(round((t - int(t)) * 1e9))
    return h


def point(t, x, y, z):
    m = msg("geometry_msgs/msg/PointStamped", t)
    m.point.x, m.point.y, m.point.z = x, y, z
    return m


def joints(t, *values):
    m = msg("sensor_msgs/msg/JointState", t)
    m.position = np.array(values, dtype=float)
    return m


def grid(values, dims=(2, 3)):
    m = new("std_msgs/msg/Float32MultiArray")
    m.data = np.asarray(values, dtype=np.float32)
    for n, size in enumerate(dims):
        d = new("std_msgs/msg/MultiArrayDimension")
        d.label, d.size, d.stride = f"d{n}", size, 0
        m.layout.dim.append(d)
    return m


def former(text=MAP):
    return SampleFormer(parse_topic_map(text), compile_model(MODEL))


# ------------------------------------------------------------------------------ the checks
def write(tmp_path, text: str):
    (tmp_path / "m.toml").write_text(MODEL)
    (tmp_path / "map.toml").write_text(text)
    return [str(tmp_path / "m.toml"), "--topics", str(tmp_path / "map.toml")]


def test_the_shipped_map_checks_against_the_hri_model(capsys):
    assert cli_main(["check", "hri_disassembly", "--topics", "hri_disassembly"]) == 0
    assert "8 fields from 7 topics" in capsys.readouterr().out


def test_a_good_map_checks(tmp_path, capsys):
    assert cli_main(["check", *write(tmp_path, MAP)]) == 0


@pytest.mark.parametrize(
    "change, where, message",
    [
        (
            ('path = "point"', 'path = "pointt"'),
            (14, 8),
            "geometry_msgs/msg/PointStamped has no field 'pointt'",
        ),
        (
            ('type = "geometry_msgs/msg/PointStamped"', 'type = "geometry_msgs/msg/Pointt"'),
            (13, 8),
            "unknown message type 'geometry_msgs/msg/Pointt'",
        ),
        (
            ('path = "position[1:4]"', 'path = "position[1:3]"'),
            (20, 8),
            "field 'joints': the map gives shape [2], the model's is [3]",
        ),
        (
            ('path = "point"', 'path = "header"'),
            (14, 8),
            "ends at a std_msgs/msg/Header, which is no vector of numbers",
        ),
        (("max_age = 0.5", "max_age = -1"), (15, 11), "max_age must be a positive number"),
        (('stamp = "header"', 'stamp = "sent"'), (5, 9), "stamp must be one of header, receive"),
        (
            ("[fields.grid]", "[fields.grit]"),
            (11, 1),
            "the model reads field 'grid' (shape [2, 3]), which the map does not map",
        ),
    ],
)
def test_map_errors_name_the_line_and_column(tmp_path, capsys, change, where, message):
    text = MAP.replace(*change)
    with pytest.raises(SystemExit) as exc:
        cli_main(["check", *write(tmp_path, text)])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    line, col = where
    assert f"map.toml:{line}:{col}: error:" in err, err
    assert message in err


# ------------------------------------------------------------------------------ forming
def test_a_trigger_forms_a_sample_of_the_latest_values():
    f = former()
    assert f.message("/tcp", point(1.0, 0.1, 0.2, 0.3), 10.0) == []
    f.message("/joints", joints(1.0, 9, 1, 2, 3, 4), 10.0)
    f.message("/grid", grid(range(6)), 10.0)
    (s,) = f.message("/tick", header(1.2), 10.1)
    assert (s.env, s.episode, s.step, s.seq, s.t, s.reset) == (0, 0, 0, 0, 1.2, True)
    np.testing.assert_array_equal(s.fields["tcp"], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(s.fields["joints"], [1, 2, 3])
    np.testing.assert_array_equal(s.fields["grid"], [[0, 1, 2], [3, 4, 5]])
    (s2,) = f.message("/tick", header(1.3), 10.2)
    assert (s2.step, s2.seq, s2.reset) == (1, 1, False)
    np.testing.assert_array_equal(s2.fields["tcp"], [0.1, 0.2, 0.3])  # still the latest


def test_a_field_older_than_max_age_is_missing_data_on_the_chosen_clock():
    f = former()
    f.message("/tcp", point(1.0, 0.1, 0.2, 0.3), 50.0)
    (s,) = f.message("/tick", header(1.5), 50.0)
    assert np.isfinite(s.fields["tcp"]).all()  # 0.5 s old by the header stamps: not past
    (s,) = f.message("/tick", header(1.6), 50.0)
    assert np.isnan(s.fields["tcp"]).all()
    assert f.problems.counts[("tcp", "stale")] == 1
    g = former(MAP.replace('stamp = "header"', 'stamp = "receive"'))
    g.message("/tcp", point(1.0, 0.1, 0.2, 0.3), 50.0)
    (s,) = g.message("/tick", header(99.0), 50.4)  # by receive times: 0.4 s
    assert s.t == 50.4 and np.isfinite(s.fields["tcp"]).all()
    (s,) = g.message("/tick", header(99.0), 50.6)
    assert np.isnan(s.fields["tcp"]).all()


def test_a_bad_message_costs_its_own_field_alone_counted_and_logged_once(caplog):
    f = former()
    f.message("/tcp", point(1.0, 0.1, 0.2, 0.3), 10.0)
    f.message("/grid", grid(range(6)), 10.0)
    with caplog.at_level(logging.WARNING, logger="cep_supervisor.ros2"):
        for k in range(3):
            f.message("/joints", joints(1.0, 9, 1), 10.0)  # too short for [1:4]
            f.message("/grid", grid(range(4), dims=(2, 2)), 10.0)  # another shape
            (s,) = f.message("/tick", header(1.0 + k * 0.1), 10.0)
            assert np.isnan(s.fields["joints"]).all() and np.isnan(s.fields["grid"]).all()
            np.testing.assert_array_equal(s.fields["tcp"], [0.1, 0.2, 0.3])
    assert f.problems.counts[("joints", "bad_length")] == 3
    assert f.problems.counts[("grid", "bad_length")] == 3
    logged = [r.getMessage() for r in caplog.records]
    assert len(logged) == 2, logged
    assert "position has 2 elements, the map reads [1:4]" in logged[0]
    assert "gives shape [2, 2], the model's is [2, 3]" in logged[1]


def test_a_topic_never_published_is_missing_data():
    f = former()
    (s,) = f.message("/tick", header(1.0), 10.0)
    assert all(np.isnan(v).all() for v in s.fields.values())
    assert s.fields["grid"].shape == (2, 3)
    f.message("/tick", header(1.1), 10.1)
    assert f.problems.counts[("tcp", "no_message")] == 2
    assert len(f.problems.first) == 3


def test_a_fixed_rate_and_episodes_from_a_topic():
    text = MAP.replace('trigger = "/tick"\ntype = "std_msgs/msg/Header"', "rate = 10.0")
    f = former(text)
    f.message("/tcp", point(1.0, 0.1, 0.2, 0.3), 10.0)
    a, b = f.tick(10.0), f.tick(10.1)
    f.message("/reset", new("std_msgs/msg/Empty"), 10.15)
    c = f.tick(10.2)
    assert [(s.episode, s.step, s.reset) for s in (a, b, c)] == [
        (0, 0, True),
        (0, 1, False),
        (1, 0, True),
    ]


def test_sync_waits_for_the_fields_of_the_triggers_stamp():
    text = MAP.replace('stamp = "header"', 'stamp = "header"\nsync = true\nsync_timeout = 0.2')
    f = former(text)
    f.message("/tcp", point(0.9, 0.0, 0.0, 0.0), 10.0)
    f.message("/joints", joints(0.9, 0, 1, 2, 3), 10.0)
    assert f.message("/tick", header(1.0), 10.0) == []  # waits for /tcp and /joints of 1.0
    assert f.message("/tcp", point(1.0, 0.1, 0.2, 0.3), 10.01) == []
    (s,) = f.message("/joints", joints(1.0, 0, 4, 5, 6), 10.02)
    np.testing.assert_array_equal(s.fields["joints"], [4, 5, 6])
    f.message("/tick", header(1.1), 10.1)
    f.message("/tcp", point(1.1, 0.1, 0.2, 0.3), 10.1)
    (late,) = f.expire(10.31)  # /joints of 1.1 never came
    assert np.isnan(late.fields["joints"]).all() and np.isfinite(late.fields["tcp"]).all()
    assert f.problems.counts[("joints", "sync_timeout")] == 1


def test_a_synchronised_field_missing_once_costs_that_sample_alone():
    """The trigger of the next stamp comes before the waiting sample times out: that sample
    has the field missing (and the others whose latest message is of the next stamp by
    then), and the next sample takes the messages of its own stamp."""
    text = MAP.replace('stamp = "header"', 'stamp = "header"\nsync = true\nsync_timeout = 0.2')
    f = former(text)
    samples = []
    for k in range(6):
        t, received = 1.0 + 0.1 * k, 10.0 + 0.01 * k
        if k != 2:
            f.message("/tcp", point(t, 0.1 * k, 0.2, 0.3), received)
        f.message("/joints", joints(t, 0, 1, 2, 3), received)
        samples += f.message("/tick", header(t), received)
    samples += f.flush()
    assert [s.t for s in samples] == pytest.approx([1.0 + 0.1 * k for k in range(6)])
    for name in ("tcp", "joints"):
        missing = [bool(np.isnan(s.fields[name]).all()) for s in samples]
        assert missing == [False, False, True, False, False, False], name
    assert f.problems.counts[("tcp", "sync_timeout")] == 1


# ------------------------------------------------------------------------------ bags
def make_bag(path, topics: dict, messages: list, store=None):
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = store or typestore()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {t: writer.add_connection(t, ty, typestore=store) for t, ty in topics.items()}
    for t_ns, topic, m in messages:
        writer.write(conns[topic], t_ns, store.serialize_cdr(m, topics[topic]))
    writer.close()


def test_a_bag_without_a_mapped_topic_is_refused_before_it_is_replayed(tmp_path, capsys):
    args = write(tmp_path, MAP)
    make_bag(
        tmp_path / "bag",
        {"/tcp": "geometry_msgs/msg/PointStamped", "/tick": "std_msgs/msg/Header"},
        [(1, "/tcp", point(1.0, 0, 0, 1)), (2, "/tick", header(1.0))],
    )
    rc = cli_main(["replay", "--model", args[0], "--topics", args[2], str(tmp_path / "bag")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "the bag has no topic /joints (joints)" in err
    assert "map.toml:18:9" in err


def test_a_damaged_bag_replays_what_it_can_and_says_so(tmp_path, capsys):
    args = write(tmp_path, MAP)
    topics = {
        "/tcp": "geometry_msgs/msg/PointStamped",
        "/tick": "std_msgs/msg/Header",
        "/joints": "sensor_msgs/msg/JointState",
        "/grid": "std_msgs/msg/Float32MultiArray",
    }
    messages = []
    for k in range(3000):
        t = 1.0 + k * 0.01
        messages += [
            (4 * k, "/tcp", point(t, 0, 0, 1)),
            (4 * k + 1, "/joints", joints(t, 0, 1, 2, 3)),
            (4 * k + 2, "/grid", grid(range(6))),
            (4 * k + 3, "/tick", header(t)),
        ]
    make_bag(tmp_path / "bag", topics, messages)
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = b"\xff" * 64  # a chunk gone bad
    mcap.write_bytes(bytes(data))
    rc = cli_main(
        [
            "replay",
            "-q",
            "--model",
            args[0],
            "--topics",
            args[2],
            str(mcap),
            "--out",
            str(tmp_path / "fb.jsonl"),
        ]
    )
    err = capsys.readouterr().err
    assert rc in (2, 4), err
    if rc == 4:
        assert "is damaged: reading stopped" in err
        assert 0 < len((tmp_path / "fb.jsonl").read_text().splitlines()) <= 3000
    else:
        assert "not a readable rosbag2 bag" in err


def test_types_come_from_the_bags_own_definitions(tmp_path, capsys):
    """A message type outside the standard set, read by the definition the bag carries."""
    from rosbags.typesys import Stores, get_typestore
    from rosbags.typesys.msg import get_types_from_msg

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(
        get_types_from_msg(
            "std_msgs/Header header\nfloat64[3] tip\nuint8 mode", "cell_msgs/msg/Tip"
        )
    )
    Tip = store.types["cell_msgs/msg/Tip"]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    msgs = [
        (
            k,
            "/tip",
            Tip(
                header=Header(stamp=Time(sec=1, nanosec=k), frame_id=""),
                tip=np.array([0.1, 0.2, 0.3 + k]),
                mode=1,
            ),
        )
        for k in range(5)
    ]
    make_bag(tmp_path / "bag", {"/tip": "cell_msgs/msg/Tip"}, msgs, store)
    model = (
        MODEL.replace("joints = [3]\ngrid = [2, 3]", "")
        .replace('J = "joints[0]"\nG = "grid[1, 2]"', "")
        .replace(" AND o.J > -100 AND o.G > -100", "")
    )
    (tmp_path / "m.toml").write_text(model)
    (tmp_path / "tip.toml").write_text(
        '[sampling]\ntrigger = "/tip"\n\n[fields.tcp]\ntopic = "/tip"\n'
        'type = "cell_msgs/msg/Tip"\npath = "tip"\n'
    )
    out = tmp_path / "fb.jsonl"
    assert (
        cli_main(
            [
                "replay",
                "-q",
                "--model",
                str(tmp_path / "m.toml"),
                "--topics",
                str(tmp_path / "tip.toml"),
                str(tmp_path / "bag"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert len(out.read_text().splitlines()) == 5
