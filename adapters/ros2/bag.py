"""rosbag2 bags (docs/ros2.md, "Bags"): read through `rosbags` (a bag directory or one `.mcap`
or `.db3` file, MCAP or SQLite storage), their messages formed into samples by the topic map's
rule on the bag's time, and written back with the feedback topics beside the original ones.

Message types come from the bag's own embedded definitions (rosbag2 MCAP bags carry them),
else from the standard set (older SQLite bags carry none).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from cep_supervisor.lang import Model
from cep_supervisor.service import protocol as P

from .former import Problems, SampleFormer, packed_state
from .topicmap import TopicMap, typestore


class BagError(Exception):
    """A bag that cannot be replayed by this map (said before anything is replayed), or one
    that is no bag at all."""


@dataclass
class BagStats:
    messages: int = 0  # read from the bag
    used: int = 0  # of mapped topics
    damaged: str | None = None  # where reading stopped, for a damaged bag
    times: dict = field(default_factory=dict)  # seq -> the log time (ns) of its sample


def open_reader(path: Path):
    """An open `rosbags` AnyReader of a bag directory or file; BagError if it is none."""
    from rosbags.highlevel import AnyReader, AnyReaderError

    try:
        reader = AnyReader([Path(path)], default_typestore=typestore())
        reader.open()
    except (AnyReaderError, FileNotFoundError, ValueError, OSError) as exc:
        raise BagError(f"{path}: not a readable rosbag2 bag: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a damaged file: whatever the storage raises
        raise BagError(f"{path}: not a readable rosbag2 bag: {type(exc).__name__}: {exc}") from None
    return reader


def with_bag_types(reader):
    """The standard message definitions and those the bag carries (the bag's win: they are
    what its messages were written by)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.EMPTY)
    store.register(dict(typestore().fielddefs))
    store.register(dict(reader.typestore.fielddefs))
    return store


def check_bag(reader, tmap: TopicMap, model: Model) -> list[str]:
    """What keeps this map from replaying this bag: a topic the model needs that the bag does
    not have, or has with another type. Returns warnings (a topic of a field the model does
    not read)."""
    from cep_supervisor.engine import build_plan

    have = {c.topic: c.msgtype for c in reader.connections}
    needed = set(build_plan(model).fields_read)
    problems, warnings = [], []
    for topic, msgtype in tmap.topics().items():
        users = [s.name for s in tmap.sources() if s.topic == topic]
        if topic == tmap.trigger:
            users.append("the trigger")
        if topic == tmap.episodes.topic:
            users.append("the episodes")
        keys = [s.key + ("topic",) for s in tmap.sources() if s.topic == topic]
        where = tmap.where(keys[0] if keys else ("sampling", "trigger"))
        if topic not in have:
            line = f"{where}: the bag has no topic {topic} ({', '.join(users)})"
            if needed & set(users) or "the trigger" in users:
                problems.append(line)
            else:
                warnings.append(line + ": missing data")
        elif have[topic] != msgtype:
            problems.append(f"{where}: {topic} is {have[topic]} in the bag, the map says {msgtype}")
    if problems:
        topics = ", ".join(f"{t} ({ty})" for t, ty in sorted(have.items())) or "none"
        raise BagError("\n".join(problems) + f"\n  the bag's topics: {topics}")
    return warnings


def bag_samples(
    reader, tmap: TopicMap, model: Model, stats: BagStats, problems: Problems | None = None
) -> Iterator[tuple[int, P.StateSample, int]]:
    """(bag message number, sample, log time in ns) of every sample the bag's messages form,
    in order; a fixed rate ticks on the bag's clock. Reading stops at damage (`stats.damaged`
    says where)."""
    former = SampleFormer(tmap, model, problems)
    wanted = set(tmap.topics())
    connections = [c for c in reader.connections if c.topic in wanted]
    period = None if tmap.rate is None else int(round(1e9 / tmap.rate))
    next_tick = None
    number = 0
    messages = reader.messages(connections=connections)
    while True:
        try:
            item = next(messages, None)
        except Exception as exc:  # noqa: BLE001 - a damaged chunk, a cut file: stop there
            stats.damaged = f"after message {number}: {type(exc).__name__}: {exc}"
            break
        if item is None:
            break
        connection, log_time, raw = item
        number += 1
        stats.messages += 1
        if period is not None:
            next_tick = log_time if next_tick is None else next_tick
            while next_tick <= log_time:
                sample = former.tick(next_tick * 1e-9)
                stats.times[sample.seq] = next_tick
                yield number, sample, next_tick
                next_tick += period
        try:
            msg = reader.deserialize(raw, connection.msgtype)
        except Exception as exc:  # noqa: BLE001 - one message the definition does not read
            former.problems.note(
                connection.topic, "bad_message",
                f"message {number} of {connection.topic} does not deserialize as "
                f"{connection.msgtype}: {exc}",
            )  # fmt: skip
            continue
        stats.used += 1
        received = log_time * 1e-9
        for sample in former.message(connection.topic, msg, received):
            stats.times[sample.seq] = log_time
            yield number, sample, log_time
        if tmap.sync:
            for sample in former.expire(received):
                stats.times[sample.seq] = log_time
                yield number, sample, log_time
    for sample in former.flush():
        yield number, sample, stats.times.setdefault(sample.seq, 0)
    expected = sum(c.msgcount for c in connections)
    if stats.damaged is None and stats.messages < expected:  # the reader skipped some
        stats.damaged = (
            f"at the end: {expected - stats.messages} of the {expected} messages of the "
            "mapped topics the bag's index counts could not be read"
        )


# ------------------------------------------------------------------------------ writing
#: the feedback topics an `--out-bag` adds (under the map's namespace), and their types
FEEDBACK_TOPICS = {
    "feedback": "std_msgs/msg/String",
    "reward": "std_msgs/msg/Float64",
    "verdict": "std_msgs/msg/String",
    "hint": "std_msgs/msg/Int8MultiArray",
    "correction": "std_msgs/msg/Float64MultiArray",
    "active": "std_msgs/msg/String",
}


def feedback_messages(fb: dict, store, action_names: list[str]) -> dict[str, object]:
    """The feedback topics' messages of one feedback map (rosbags' classes), as the node
    publishes them."""
    T = store.types
    String, Float64 = T["std_msgs/msg/String"], T["std_msgs/msg/Float64"]
    Layout, Dim = T["std_msgs/msg/MultiArrayLayout"], T["std_msgs/msg/MultiArrayDimension"]
    import numpy as np

    n = len(action_names)
    layout = Layout(dim=[Dim(label="action:" + ",".join(action_names), size=n, stride=n)],
                    data_offset=0)  # fmt: skip
    return {
        "feedback": String(data=json.dumps(fb, separators=(",", ":"))),
        "reward": Float64(data=float(fb["reward"])),
        "verdict": String(data=fb["terminate"] or ""),
        "hint": T["std_msgs/msg/Int8MultiArray"](
            layout=layout, data=np.asarray(fb["hint"], dtype=np.int8)
        ),
        "correction": T["std_msgs/msg/Float64MultiArray"](
            layout=layout, data=np.asarray(fb["correction"], dtype=np.float64)
        ),
        "active": String(data=json.dumps(fb["active"], separators=(",", ":"))),
    }


def write_out_bag(
    source: Path, target: Path, feedback: list[tuple[int, dict]], namespace: str,
    action_names: list[str],
) -> int:  # fmt: skip
    """Write `target`: every message of bag `source` as it was, and the feedback topics beside
    them at each sample's log time. Returns the messages written."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    reader = open_reader(source)
    written = 0
    try:
        writer = Writer(target, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            out_conns = {}
            for c in reader.connections:
                out_conns[c.id] = writer.add_connection(
                    c.topic, c.msgtype, msgdef=c.msgdef.data if c.msgdef.data else None,
                    rihs01=c.digest if c.msgdef.data else None,
                    typestore=None if c.msgdef.data else reader.typestore,
                    serialization_format=getattr(c.ext, "serialization_format", "cdr"),
                    offered_qos_profiles=getattr(c.ext, "offered_qos_profiles", []),
                )  # fmt: skip
            fb_conns = {
                name: writer.add_connection(f"{namespace}/{name}", msgtype, typestore=store)
                for name, msgtype in FEEDBACK_TOPICS.items()
            }
            pending = sorted(feedback, key=lambda item: item[0])
            k = 0

            def emit_until(t: int | None) -> None:
                nonlocal k, written
                while k < len(pending) and (t is None or pending[k][0] <= t):
                    at, fb = pending[k]
                    for name, msg in feedback_messages(fb, store, action_names).items():
                        data = store.serialize_cdr(msg, FEEDBACK_TOPICS[name])
                        writer.write(fb_conns[name], at, data)
                        written += 1
                    k += 1

            for c, log_time, raw in reader.messages():
                writer.write(out_conns[c.id], log_time, raw)
                written += 1
                emit_until(log_time)
            emit_until(None)
        finally:
            writer.close()
    finally:
        reader.close()
    return written


def wire_states(samples: Iterator[tuple[int, P.StateSample, int]]):
    """`bag_samples` in the form replay reads a recording's states: (number, no key, the
    state's msgpack bytes as an agent sends them, log time in ns)."""
    for number, sample, log_time in samples:
        yield number, None, packed_state(sample), log_time
