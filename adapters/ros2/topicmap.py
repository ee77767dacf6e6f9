"""The topic map (docs/ros2.md, "The topic map"): a small TOML file beside the model that says,
for each of the model's fields, which ROS 2 topic, message type and path inside the message
gives it, and how samples are formed from the topics.

    [sampling]
    trigger = "/hri/task"      # a sample on each message of this topic (or: rate = 100.0)
    stamp = "header"           # the sample's time: the trigger's header stamp, or "receive"

    [fields.tcp]
    topic = "/iiwa/tcp_pose"
    type = "geometry_msgs/msg/PoseStamped"
    path = "pose.position"

Loading a map checks it alone (keys, types, paths against the message definitions); `check`
checks it against a model too (every field the model reads mapped, the shapes). Every problem
is a `Diagnostic` with the file's line and column, as a model's errors are.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path

from cep_supervisor.lang import Model, ModelError
from cep_supervisor.lang.loader import Diagnostic
from cep_supervisor.lang.sourcemap import SourceMap, format_path

from .paths import CompiledPath, PathError, compile_path

QOS = ("sensor_data", "reliable")
STAMPS = ("header", "receive")
EPISODE_TYPES = {  # what a message on the episodes topic means
    "std_msgs/msg/Empty": "reset",
    "std_msgs/msg/Bool": "reset",  # true: a new episode starts
    "std_msgs/msg/Int32": "number",
    "std_msgs/msg/Int64": "number",
    "std_msgs/msg/UInt32": "number",
    "std_msgs/msg/UInt64": "number",
}
MAPS_PACKAGE = "cep_supervisor.adapters.ros2"


@cache
def typestore():
    """The standard message definitions (rosbags' store of the newest ROS 2 release), which
    the map's types and paths are checked against."""
    from rosbags.typesys import Stores, get_typestore

    store = getattr(Stores, "ROS2_KILTED", None) or Stores.LATEST
    return get_typestore(store)


@dataclass
class FieldSource:
    """Where one sample field comes from: a topic's messages at a path, or the field's own
    value (`previous` of another field) in the sample before."""

    name: str
    topic: str | None = None
    type: str | None = None
    path: CompiledPath | None = None
    max_age: float | None = None
    qos: str = "sensor_data"
    previous: str | None = None  # this field is that field's value in the sample before
    key: tuple = ()  # where it is in the map file (for errors)


@dataclass
class EpisodeSource:
    topic: str | None = None
    type: str | None = None
    service: str | None = None

    @property
    def kind(self) -> str | None:
        return EPISODE_TYPES.get(self.type) if self.type else None


@dataclass
class TopicMap:
    source: str
    text: str
    fields: dict[str, FieldSource]
    action: FieldSource | None = None
    trigger: str | None = None
    trigger_type: str | None = None
    trigger_qos: str = "sensor_data"
    rate: float | None = None
    stamp: str = "header"
    sync: bool = False
    sync_timeout: float = 0.1
    env: int | str = 0
    namespace: str = "/cep"
    episodes: EpisodeSource = field(default_factory=EpisodeSource)
    sourcemap: SourceMap | None = None

    def topics(self) -> dict[str, str]:
        """Every topic the node subscribes to, with its message type."""
        out: dict[str, str] = {}
        for src in self.sources():
            if src.topic:
                out[src.topic] = src.type
        if self.trigger:
            out.setdefault(self.trigger, self.trigger_type)
        if self.episodes.topic:
            out.setdefault(self.episodes.topic, self.episodes.type)
        return out

    def sources(self) -> list[FieldSource]:
        """The fields' sources, the action's last."""
        return [*self.fields.values(), *([self.action] if self.action else [])]

    def qos_of(self, topic: str) -> str:
        """A topic's QoS: reliable if any of its users asks for it."""
        asked = [s.qos for s in self.sources() if s.topic == topic]
        if topic == self.trigger:
            asked.append(self.trigger_qos)
        return "reliable" if "reliable" in asked else "sensor_data"

    def where(self, key: tuple) -> str:
        pos = self.sourcemap.locate(key) if self.sourcemap else None
        return f"{self.source}:{pos[0]}:{pos[1]}" if pos else self.source

    def model_metadata(self) -> dict[str, str]:
        return {"source": self.source, "text": self.text}


class _Loader:
    def __init__(self, text: str, source: str, store=None):
        self.text, self.source = text, source
        self.store = store or typestore()
        self.map = SourceMap(text)
        self.diags: list[Diagnostic] = []

    def error(self, key: tuple, message: str) -> None:
        pos = self.map.locate(key)
        line, col = pos if pos else (None, None)
        self.diags.append(Diagnostic(self.source, line, col, format_path(key), message))

    def get(self, table: dict, key: str, types, where: tuple, required=False, default=None):
        if key not in table:
            if required:
                self.error(where, f"missing required key {key!r}")
            return default
        value = table[key]
        if isinstance(value, bool) and bool not in types:
            ok = False
        else:
            ok = isinstance(value, types)
        if not ok:
            names = " or ".join(
                {str: "a string", float: "a number", int: "a whole number", bool: "true or false",
                 list: "a list", dict: "a table"}[t] for t in types
            )  # fmt: skip
            self.error(where + (key,), f"{key} must be {names}, got {value!r}")
            return default
        return value

    def seconds(self, table: dict, key: str, where: tuple, default=None):
        value = self.get(table, key, (int, float), where, default=default)
        if value is not None and (not math.isfinite(value) or value <= 0):
            self.error(where + (key,), f"{key} must be a positive number of seconds, got {value}")
            return default
        return None if value is None else float(value)

    def msgtype(self, table: dict, where: tuple, required=True) -> str | None:
        name = self.get(table, "type", (str,), where, required=required)
        if name is None:
            return None
        if name not in self.store.fielddefs:
            close = [
                t for t in typestore().fielddefs if t.rsplit("/", 1)[-1] == name.split("/")[-1]
            ]
            hint = f" (did you mean {close[0]}?)" if close else ""
            self.error(where + ("type",), f"unknown message type {name!r}{hint}")
            return None
        return name

    def topic(self, table: dict, key: str, where: tuple, required=True) -> str | None:
        name = self.get(table, key, (str,), where, required=required)
        if name is not None and not name.startswith("/") and not name[:1].isalpha():
            self.error(where + (key,), f"{name!r} is no topic name")
            return None
        return name

    def source_of(self, name: str, table: dict, where: tuple) -> FieldSource:
        known = {"topic", "type", "path", "max_age", "qos", "previous"}
        for key in table:
            if key not in known:
                self.error(
                    where + (key,), f"unknown key {key!r} (one of {', '.join(sorted(known))})"
                )
        src = FieldSource(name, key=where)
        src.previous = self.get(table, "previous", (str,), where)
        if src.previous is not None:
            if set(table) - {"previous"}:
                self.error(where, "a field with `previous` takes no topic of its own")
            return src
        src.topic = self.topic(table, "topic", where)
        src.type = self.msgtype(table, where)
        path = self.get(table, "path", (str,), where, required=True)
        src.max_age = self.seconds(table, "max_age", where)
        src.qos = self.get(table, "qos", (str,), where, default="sensor_data")
        if src.qos not in QOS:
            self.error(where + ("qos",), f"qos must be one of {', '.join(QOS)}, got {src.qos!r}")
            src.qos = "sensor_data"
        if src.type and path is not None:
            try:
                src.path = compile_path(self.store, src.type, path)
            except PathError as exc:
                self.error(where + ("path",), f"path {path!r}: {exc}")
        return src

    def run(self) -> TopicMap:
        try:
            doc = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as exc:  # as a model file's (lang/loader.py)
            msg = str(exc)
            where = re.search(r"\(at line (\d+), column (\d+)\)", msg)
            line, col = (int(where[1]), int(where[2])) if where else (None, None)
            msg = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
            msg = re.sub(r"\s*\(at end of document\)", " at the end of the file", msg)
            raise ModelError([Diagnostic(self.source, line, col, "", f"TOML: {msg}")]) from None
        for key in doc:
            if key not in ("sampling", "episodes", "fields", "action"):
                self.error((key,), f"unknown table [{key}] (sampling, episodes, fields, action)")
        tmap = TopicMap(self.source, self.text, {}, sourcemap=self.map)
        sampling = self.get(doc, "sampling", (dict,), (), default={})
        self._sampling(tmap, sampling)
        fields = self.get(doc, "fields", (dict,), (), required=True, default={})
        for name, table in fields.items():
            if not isinstance(table, dict):
                self.error(("fields", name), f"fields.{name} must be a table")
                continue
            tmap.fields[name] = self.source_of(name, table, ("fields", name))
        for src in tmap.fields.values():
            if src.previous is not None and src.previous not in tmap.fields:
                self.error(src.key + ("previous",), f"previous = {src.previous!r}: no such field")
            elif src.previous is not None and tmap.fields[src.previous].previous is not None:
                self.error(src.key + ("previous",), "previous of a field that is itself previous")
        action = self.get(doc, "action", (dict,), ())
        if action is not None:
            tmap.action = self.source_of("action", action, ("action",))
            if tmap.action.previous is not None:
                self.error(("action", "previous"), "the action comes from a topic")
        episodes = self.get(doc, "episodes", (dict,), (), default={})
        self._episodes(tmap, episodes)
        self._trigger(tmap)
        if self.diags:
            raise ModelError(self.diags)
        return tmap

    def _sampling(self, tmap: TopicMap, table: dict) -> None:
        w = ("sampling",)
        known = {"trigger", "type", "qos", "rate", "stamp", "sync", "sync_timeout", "env",
                 "namespace"}  # fmt: skip
        for key in table:
            if key not in known:
                self.error(w + (key,), f"unknown key {key!r} (one of {', '.join(sorted(known))})")
        tmap.trigger = self.topic(table, "trigger", w, required=False)
        tmap.trigger_type = self.msgtype(table, w, required=False) if "type" in table else None
        tmap.trigger_qos = self.get(table, "qos", (str,), w, default="sensor_data")
        if tmap.trigger_qos not in QOS:
            self.error(w + ("qos",), f"qos must be one of {', '.join(QOS)}")
        tmap.rate = self.get(table, "rate", (int, float), w)
        if tmap.rate is not None:
            if not math.isfinite(tmap.rate) or tmap.rate <= 0:
                self.error(w + ("rate",), f"rate must be a positive number of Hz, got {tmap.rate}")
            tmap.rate = float(tmap.rate)
        if (tmap.trigger is None) == (tmap.rate is None):
            self.error(w, "[sampling] needs one of trigger (a topic) or rate (Hz)")
        tmap.stamp = self.get(table, "stamp", (str,), w, default="header")
        if tmap.stamp not in STAMPS:
            self.error(w + ("stamp",), f"stamp must be one of {', '.join(STAMPS)}")
        tmap.sync = self.get(table, "sync", (bool,), w, default=False)
        if tmap.sync and tmap.trigger is None:
            self.error(w + ("sync",), "sync waits for the fields stamped like a trigger")
        tmap.sync_timeout = self.seconds(table, "sync_timeout", w, default=0.1)
        env = self.get(table, "env", (int, str), w, default=0)
        tmap.env = env
        tmap.namespace = self.get(table, "namespace", (str,), w, default="/cep").rstrip("/")
        if not tmap.namespace.startswith("/"):
            self.error(w + ("namespace",), "namespace starts with /")

    def _episodes(self, tmap: TopicMap, table: dict) -> None:
        w = ("episodes",)
        for key in table:
            if key not in ("topic", "type", "service"):
                self.error(w + (key,), f"unknown key {key!r} (topic, type, service)")
        ep = EpisodeSource()
        ep.topic = self.topic(table, "topic", w, required=False)
        ep.service = self.topic(table, "service", w, required=False)
        if ep.topic is not None:
            ep.type = self.msgtype(table, w)
            if ep.type is not None and ep.type not in EPISODE_TYPES:
                self.error(
                    w + ("type",),
                    f"an episodes topic is one of {', '.join(EPISODE_TYPES)} (the episode's "
                    "number, or a new episode on each message), got " + repr(ep.type),
                )
        tmap.episodes = ep

    def _trigger(self, tmap: TopicMap) -> None:
        if tmap.trigger is None:
            return
        mapped = {s.topic: s.type for s in tmap.sources() if s.topic}
        if tmap.trigger_type is None:
            tmap.trigger_type = mapped.get(tmap.trigger)
            if tmap.trigger_type is None and not self.diags:
                self.error(
                    ("sampling", "trigger"),
                    f"the trigger {tmap.trigger} is no field's topic: give its type too",
                )
        elif tmap.trigger in mapped and mapped[tmap.trigger] != tmap.trigger_type:
            self.error(("sampling", "type"), "the trigger's type is not its field's")
        for src in tmap.sources():
            others = [s for s in tmap.sources() if s.topic == src.topic and s.type != src.type]
            if src.topic and others:
                self.error(src.key + ("type",), f"{src.topic} is mapped with two types")


def resolve_map_path(name_or_path: str | Path) -> Path:
    """A map file as given, or a shipped map by its name (e.g. "hri_disassembly")."""
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = resources.files(MAPS_PACKAGE).joinpath("maps", f"{name_or_path}.toml")
    if shipped.is_file():
        return Path(str(shipped))
    raise FileNotFoundError(
        f"no topic map {name_or_path!r} (a file, or one of: {', '.join(shipped_maps())})"
    )


def shipped_maps() -> list[str]:
    folder = resources.files(MAPS_PACKAGE).joinpath("maps")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_topic_map(name_or_path: str | Path, store=None) -> TopicMap:
    """Read and check a topic map; ModelError (line and column of each problem) if it is
    wrong. `store`: the message definitions known (default: the standard set; a bag's
    replay adds the bag's own)."""
    path = resolve_map_path(name_or_path)
    return _Loader(path.read_text(encoding="utf-8"), str(path), store).run()


def parse_topic_map(text: str, source: str = "<string>", store=None) -> TopicMap:
    return _Loader(text, source, store).run()


def check_against(tmap: TopicMap, model: Model) -> tuple[list[Diagnostic], list[str]]:
    """The map checked against a model: every field the model reads is mapped, each mapped
    field's shape fits the model's, the action has the model's length. Returns (errors,
    warnings)."""
    from cep_supervisor.engine import build_plan

    errors: list[Diagnostic] = []
    warnings: list[str] = []

    def error(key: tuple, message: str) -> None:
        pos = tmap.sourcemap.locate(key) if tmap.sourcemap else None
        line, col = pos if pos else (None, None)
        errors.append(Diagnostic(tmap.source, line, col, format_path(key), message))

    read = set(build_plan(model).fields_read)
    declared = dict(model.fields or {})
    first = ("fields", next(iter(tmap.fields))) if tmap.fields else ()
    for name in sorted(read - set(tmap.fields)):
        shape = declared.get(name)
        what = f" (shape {list(shape)})" if shape is not None else ""
        error(first, f"the model reads field {name!r}{what}, which the map does not map")
    for name in sorted(set(declared) - read - set(tmap.fields)):
        warnings.append(f"{tmap.source}: field {name!r} of the model is not mapped (it is not "
                        "read either: its samples leave it out)")  # fmt: skip
    for name, src in tmap.fields.items():
        if name not in read and name not in declared:
            warnings.append(
                f"{tmap.where(src.key)}: field {name!r} is mapped, but model "
                f"{model.name!r} neither reads nor declares it"
            )
        shape = declared.get(name)
        mine = _shape_of(tmap, src)
        if shape is None or mine is None:
            continue
        if not _fits(mine, shape):
            shown = [("n" if d is None else d) for d in mine]
            key = src.key + (("path",) if src.path else ("previous",))
            error(key, f"field {name!r}: the map gives shape {shown}, the model's is {list(shape)}")
    if tmap.action is not None and tmap.action.path is not None:
        mine = tmap.action.path.shape
        n = len(model.action_names)
        if not tmap.action.path.multiarray and not _fits(mine, (n,)):
            error(("action", "path"), f"the action has {n} components, the map gives {list(mine)}")
    return errors, warnings


def _shape_of(tmap: TopicMap, src: FieldSource):
    if src.previous is not None:
        other = tmap.fields.get(src.previous)
        return None if other is None else _shape_of(tmap, other)
    if src.path is None or src.path.multiarray:
        return None  # a MultiArray's shape is its layout's: known from each message
    return src.path.shape


def _fits(mine: tuple, theirs: tuple) -> bool:
    return len(mine) == len(theirs) and all(
        a is None or a == b for a, b in zip(mine, theirs, strict=True)
    )
