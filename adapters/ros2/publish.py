"""Sample fields as ROS 2 messages, by a topic map read backwards (docs/ros2.md, "The
reference task over ROS 2"): what `cep-supervisor sim --ros2` publishes, and what `sim --bag`
and the tests write to bags.

`TopicWriter.messages(fields, t)` gives one message per mapped topic (its header stamped `t`),
as rclpy messages (`rclpy_factory`) or as rosbags' (`rosbags_factory`).
"""

from __future__ import annotations

import importlib

import numpy as np

from .paths import set_stamp, write
from .topicmap import TopicMap, typestore

_DTYPES = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "octet": np.uint8,
    "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16,
    "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64,
    "float32": np.float32, "float64": np.float64,
}  # fmt: skip


def rclpy_factory():
    """Makes empty rclpy messages by type name ("geometry_msgs/msg/Pose")."""
    cache: dict[str, type] = {}

    def new(msgtype: str):
        cls = cache.get(msgtype)
        if cls is None:
            package, kind, name = msgtype.split("/")
            cls = cache[msgtype] = getattr(importlib.import_module(f"{package}.{kind}"), name)
        return cls()

    return new


def rosbags_factory(store=None):
    """Makes empty rosbags messages by type name (rosbags' classes take every field)."""
    store = store or typestore()

    def new(msgtype: str):
        kwargs = {}
        for name, (kind, detail) in store.fielddefs[msgtype][1]:
            if kind == 1:  # a base type
                base = detail[0]
                kwargs[name] = "" if base in ("string", "wstring") else (
                    False if base == "bool" else 0.0 if base.startswith("float") else 0
                )  # fmt: skip
            elif kind == 2:
                kwargs[name] = new(detail)
            else:
                inner, size = detail
                count = size if kind == 3 else 0
                if inner[0] == 1 and inner[1][0] in _DTYPES:
                    kwargs[name] = np.zeros(count, dtype=_DTYPES[inner[1][0]])
                elif inner[0] == 1:
                    kwargs[name] = [""] * count
                else:
                    kwargs[name] = [new(inner[1]) for _ in range(count)]
        return store.types[msgtype](**kwargs)

    return new


class TopicWriter:
    """The mapped topics' messages for given field values (see the module's docstring).
    A field with `previous` is not published (the node derives it)."""

    def __init__(self, tmap: TopicMap, new):
        self.tmap, self.new = tmap, new
        self.names = _joint_names(tmap)
        self.topics: dict[str, str] = {}
        for src in tmap.sources():
            if src.topic:
                self.topics[src.topic] = src.type
        if tmap.trigger and tmap.trigger not in self.topics:
            self.topics[tmap.trigger] = tmap.trigger_type

    def messages(self, fields: dict, t: float, action=None) -> dict[str, object]:
        """{topic: message}, the trigger's last (publish them in this order)."""
        out = {topic: self.new(msgtype) for topic, msgtype in self.topics.items()}
        for src in self.tmap.fields.values():
            if src.topic and src.name in fields:
                write(src.path, out[src.topic], fields[src.name], self.new)
        if self.tmap.action is not None and action is not None:
            write(self.tmap.action.path, out[self.tmap.action.topic], action, self.new)
        for topic, msg in out.items():
            if hasattr(msg, "header"):
                set_stamp(msg, t)
            if topic in self.names and hasattr(msg, "name"):
                msg.name = list(self.names[topic])
        if self.tmap.trigger in out:
            out[self.tmap.trigger] = out.pop(self.tmap.trigger)
        return out


def _joint_names(tmap: TopicMap) -> dict[str, list[str]]:
    """A JointState's `name` list where the map reads its positions one by one
    (`position[2]`): each named after its field."""
    names: dict[str, list[str]] = {}
    for src in tmap.fields.values():
        if src.type != "sensor_msgs/msg/JointState" or src.path is None:
            continue
        first = src.path.steps[0]
        if first.name == "position" and first.index and isinstance(first.index[0], int):
            row = names.setdefault(src.topic, [])
            row.extend([""] * (first.index[0] + 1 - len(row)))
            row[first.index[0]] = src.name
    return names
