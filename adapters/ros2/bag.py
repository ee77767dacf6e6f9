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

import numpy as np

from cep_supervisor.lang import Model
from cep_supervisor.service import protocol as P

from .cdr import Decoded, Group, TopicReader
from .columnar import Chunk, ChunkFormer
from .former import Problems, SampleFormer
from .paths import FieldProblem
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
    what its messages were written by). The two stores' definitions and generated classes
    side by side, the bag's over the standard ones: registering the standard set again
    (generating its code) took longer than a bag's replay."""
    from rosbags.typesys import Stores, get_typestore

    standard, bag = typestore(), reader.typestore
    store = get_typestore(Stores.EMPTY)
    store.fielddefs = {**standard.fielddefs, **bag.fielddefs}
    store.types = {**standard.types, **bag.types}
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


#: messages read, decoded and formed together (docs/ros2.md, "Performance")
CHUNK = 8192


def bag_samples(
    reader, tmap: TopicMap, model: Model, stats: BagStats, problems: Problems | None = None,
    store=None,
) -> Iterator[tuple[int, P.StateSample, int]]:  # fmt: skip
    """(bag message number, sample, log time in ns) of every sample the bag's messages form,
    in order; a fixed rate ticks on the bag's clock. Reading stops at damage (`stats.damaged`
    says where). `store`: the message definitions (`with_bag_types(reader)`).

    The messages are read a chunk at a time: each topic's numbers straight from the bytes,
    as columns (`cdr.TopicReader`; rosbags deserialises what that does not read), and the
    chunk's samples formed at once (`columnar.ChunkFormer`), else message by message by the
    same former."""
    former = SampleFormer(tmap, model, problems)
    chunks = ChunkFormer(former)
    store = store if store is not None else with_bag_types(reader)
    wanted = set(tmap.topics())
    connections = [c for c in reader.connections if c.topic in wanted]
    readers = {c.topic: _topic_reader(store, tmap, former, c) for c in connections}
    clock = _Clock(None if tmap.rate is None else int(round(1e9 / tmap.rate)))
    messages = reader.messages(connections=connections)
    number = 0
    while True:
        items = []
        try:
            for item in messages:
                items.append(item)
                if len(items) == CHUNK:
                    break
        except Exception as exc:  # noqa: BLE001 - a damaged chunk, a cut file: stop there
            stats.damaged = f"after message {number + len(items)}: {type(exc).__name__}: {exc}"
        if not items:
            break
        yield from _chunk(items, number, reader, readers, former, chunks, clock, stats)
        number += len(items)
        stats.messages += len(items)
        if stats.damaged is not None or len(items) < CHUNK:
            break
    for sample in former.flush():
        yield number, sample, stats.times.setdefault(sample.seq, 0)
    expected = sum(c.msgcount for c in connections)
    if stats.damaged is None and stats.messages < expected:  # the reader skipped some
        stats.damaged = (
            f"at the end: {expected - stats.messages} of the {expected} messages of the "
            "mapped topics the bag's index counts could not be read"
        )


def _topic_reader(store, tmap: TopicMap, former: SampleFormer, connection) -> TopicReader:
    sources = former.by_topic.get(connection.topic, [])
    stamp = connection.topic == tmap.trigger or any(s.path.stamped for s in sources)
    episode = tmap.episodes.kind if connection.topic == tmap.episodes.topic else None
    paths = {s.name: s.path for s in sources}
    return TopicReader(store, connection.msgtype, paths, stamp=stamp, episode=episode)


@dataclass
class _Clock:
    """A fixed rate's ticks on the bag's clock (ns): `period` None without one."""

    period: int | None
    next_tick: int | None = None

    def ticks(self, log_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ticks due by these messages' log times, and the place of the message each
        comes before (a tick is due before the first message not earlier than it)."""
        ticks: list[int] = []
        places: list[int] = []
        if self.period is not None:
            due = self.next_tick
            for j, at in enumerate(log_ns.tolist()):
                due = at if due is None else due
                while due <= at:
                    ticks.append(due)
                    places.append(j)
                    due += self.period
            self.next_tick = due
        return np.asarray(ticks, dtype=np.int64), np.asarray(places, dtype=np.int64)


def _chunk(items, number0, reader, readers, former, chunks, clock, stats):
    """The samples of one chunk of messages (see `bag_samples`)."""
    log_ns = np.fromiter((t for _, t, _ in items), dtype=np.int64, count=len(items))
    by_topic: dict[str, list[int]] = {}
    for j, (c, _, _) in enumerate(items):
        by_topic.setdefault(c.topic, []).append(j)
    chunk = Chunk(log_ns)
    for topic, places in by_topic.items():
        connection = items[places[0]][0]
        where = np.asarray(places, dtype=np.int64)
        groups, unread = readers[topic].many([items[j][2] for j in places])
        parts = [(where[g.rows], g) for g in groups]
        for k in unread.tolist():
            j = places[k]
            c, _, raw = items[j]
            try:
                msg = reader.deserialize(raw, c.msgtype)
            except Exception as exc:  # noqa: BLE001 - one message the definition does not read
                former.problems.note(
                    c.topic, "bad_message",
                    f"message {number0 + j + 1} of {c.topic} does not deserialize as "
                    f"{c.msgtype}: {exc}",
                )  # fmt: skip
                continue
            parts.append((np.array([j]), _one_row(former.read(topic, msg))))
        stats.used += sum(len(w) for w, _ in parts)
        chunk.topics[topic] = parts
        del connection
    chunk.ticks, chunk.tick_places = clock.ticks(log_ns)
    formed = chunks.form(chunk)
    if formed is None:
        formed = _one_by_one(chunk, former)
    tick_ns = chunk.ticks.tolist()
    ticked = 0
    for place, sample in formed:
        if former.tmap.rate is not None:
            at = tick_ns[ticked]
            ticked += 1
        else:
            at = int(log_ns[place])
        stats.times[sample.seq] = at
        yield number0 + place + 1, sample, at


def _one_row(decoded: Decoded) -> Group:
    values = {
        name: v if isinstance(v, FieldProblem) else np.asarray(v)[None]
        for name, v in decoded.values.items()
    }
    stamps = None if decoded.stamp is None else np.array([decoded.stamp])
    return Group(np.zeros(1, dtype=np.int64), values, stamps, [decoded.episode])


def _one_by_one(chunk: Chunk, former: SampleFormer) -> list[tuple[int, P.StateSample]]:
    """The chunk's messages taken one by one, in their order (the reference rule)."""
    messages: dict[int, tuple[str, Decoded]] = {}
    for topic, parts in chunk.topics.items():
        for where, group in parts:
            for k, j in enumerate(where.tolist()):
                values = {
                    n: v if isinstance(v, FieldProblem) else v[k] for n, v in group.values.items()
                }
                stamp = None if group.stamps is None else float(group.stamps[k])
                episode = None if group.episodes is None else group.episodes[k]
                messages[j] = (topic, Decoded(values, stamp, episode))
    ticks = chunk.tick_places.tolist() if chunk.tick_places is not None else []
    tick_ns = chunk.ticks.tolist() if chunk.ticks is not None else []
    out: list[tuple[int, P.StateSample]] = []
    t = 0
    for j, at in enumerate(chunk.log_ns.tolist()):
        while t < len(ticks) and ticks[t] <= j:
            out.append((j, former.tick(tick_ns[t] * 1e-9)))
            t += 1
        if j not in messages:
            continue  # (it could not be read)
        topic, decoded = messages[j]
        received = at * 1e-9
        out += [(j, s) for s in former.take(topic, decoded, received)]
        if former.tmap.sync:
            out += [(j, s) for s in former.expire(received)]
    return out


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


def replay_items(samples: Iterator[tuple[int, P.StateSample, int]]):
    """`bag_samples` in the form replay reads a recording's states: (number, no key, the
    state, log time in ns); replay takes the samples as they are (`intake.sample_columns`)."""
    for number, sample, log_time in samples:
        yield number, None, sample, log_time
