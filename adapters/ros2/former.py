"""From ROS 2 messages to state samples, by the topic map's rule (docs/ros2.md, "How a sample
is formed"): the same for the live node (messages as they arrive, the node's clock) and for a
bag (messages in the bag's order, its log times as the receive times).

- Each field holds the latest value read from its topic. A sample is formed on each message of
  the trigger topic, or at a fixed rate.
- With `sync`, a triggered sample waits (up to `sync_timeout`) for every stamped field to have
  a message with the trigger's stamp that no sample has used (ROS's exact time
  synchroniser); one that has none by then is missing data in that sample, and a message it
  did not use (of a later stamp) is there for the sample of its own stamp.
- A field is missing data (NaN) where it has had no message yet, where its latest is older than
  its `max_age`, or where its latest message did not fit (a wrong length, a path not in it):
  each such problem is counted, and logged once per field and kind; no other field is touched.
- The sample's time is the trigger's header stamp (`stamp = "header"`, the default) or its
  receive time (`stamp = "receive"`); a field's age is measured on the same clock (a field
  without a header, by receive times).
- Episodes: a new episode starts at the next sample after a reset (an episodes topic's
  message, or the reset service); `step` counts the samples of the episode, `seq` all.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from cep_supervisor.lang import Model
from cep_supervisor.service import protocol as P

from .cdr import Decoded
from .paths import BAD_LENGTH, BAD_VALUE, NO_MESSAGE, STALE, FieldProblem, read, stamp_of
from .topicmap import FieldSource, TopicMap

log = logging.getLogger("cep_supervisor.ros2")

SYNC_TIMEOUT = "sync_timeout"
STAMP_TOLERANCE = 1e-9  # s: stamps equal to within a nanosecond (sec, nanosec) are the same


@dataclass
class Problems:
    """Problems with the topics' data, counted by (field, code); each kind logged once."""

    counts: Counter = field(default_factory=Counter)
    first: dict = field(default_factory=dict)  # (field, code) -> its first detail
    new: list = field(default_factory=list)  # kinds seen for the first time, not yet reported

    def note(self, name: str, code: str, detail: str, count: int = 1) -> None:
        key = (name, code)
        self.counts[key] += count
        if key not in self.first:
            self.first[key] = detail
            self.new.append(key)
            log.warning("field %s: %s: %s (counted; logged once)", name, code, detail)

    def total(self) -> int:
        return sum(self.counts.values())

    def take_new(self) -> list[tuple[str, str, str]]:
        out = [(n, c, self.first[(n, c)]) for n, c in self.new]
        self.new.clear()
        return out


@dataclass
class _Latest:
    value: np.ndarray
    stamp: float | None  # header stamp (s), where the message has one
    received: float  # receive time (s)
    fresh: bool = True  # not used by a sample yet
    ok: bool = True  # False: the message did not fit; value is NaN


class SampleFormer:
    """Forms `StateSample`s from messages by a topic map (see the module's docstring)."""

    def __init__(self, tmap: TopicMap, model: Model, problems: Problems | None = None):
        self.tmap = tmap
        self.model = model
        self.problems = problems or Problems()
        self.shapes = dict(model.fields or {})
        self.by_topic: dict[str, list[FieldSource]] = {}
        for src in tmap.sources():
            if src.topic:
                self.by_topic.setdefault(src.topic, []).append(src)
        self.direct = [s for s in tmap.fields.values() if s.previous is None]
        self.derived = [s for s in tmap.fields.values() if s.previous is not None]
        self.synced = [
            s for s in tmap.sources()
            if s.topic and s.topic != tmap.trigger and s.path is not None and s.path.stamped
        ]  # fmt: skip
        self.synced_names = {s.name for s in self.synced}
        self.latest: dict[str, _Latest] = {}
        self.previous: dict[str, np.ndarray] = {}
        self.episode = 0
        self.step = 0
        self.seq = 0
        self.reset_next = True  # the next sample starts an episode
        self.pending: tuple[float, float] | None = None  # a synced trigger: (t, received)
        self.samples = 0

    # ------------------------------------------------------------------------------ input
    def message(self, topic: str, msg, received: float) -> list[P.StateSample]:
        """Take one message object of `topic` (rclpy's or rosbags') received at `received`
        (s); the samples it completes."""
        return self.take(topic, self.read(topic, msg), received)

    def read(self, topic: str, msg) -> Decoded:
        """A message object's numbers by the map's paths (`cdr.TopicReader` reads the same
        from its bytes)."""
        values: dict = {}
        for src in self.by_topic.get(topic, ()):
            try:
                values[src.name] = read(src.path, msg)
            except FieldProblem as exc:
                values[src.name] = exc
            except (AttributeError, TypeError, ValueError, IndexError) as exc:
                values[src.name] = FieldProblem(
                    BAD_VALUE,
                    f"{src.path.text} cannot be read: {type(exc).__name__}: {exc}",
                )
        stamp = None
        if hasattr(msg, "header"):
            stamp = stamp_of(msg)
        elif hasattr(msg, "stamp"):  # a Header itself
            stamp = msg.stamp.sec + msg.stamp.nanosec * 1e-9
        episode = None
        if topic == self.tmap.episodes.topic:
            if self.tmap.episodes.kind == "number":
                episode = int(msg.data)
            else:  # Empty, or Bool true
                episode = bool(getattr(msg, "data", True))
        return Decoded(values, stamp, episode)

    def take(self, topic: str, decoded: Decoded, received: float) -> list[P.StateSample]:
        """Take one message's numbers (`read`, or `cdr.TopicReader`); the samples it
        completes."""
        out: list[P.StateSample] = []
        if topic == self.tmap.episodes.topic:
            self._episode_message(decoded.episode)
        for src in self.by_topic.get(topic, ()):
            stamp = decoded.stamp if src.path.stamped else None
            self._take(src, decoded.values[src.name], stamp, received)
        if topic == self.tmap.trigger:
            t = received
            if self.tmap.stamp == "header" and decoded.stamp is not None:
                t = decoded.stamp
            if self.pending is not None:  # the one before waited in vain
                out.append(self._form_pending(timed_out=True))
            if self.tmap.sync:
                self.pending = (t, received)
            else:
                out.append(self._form(t, received))
        if self.pending is not None and self._complete():
            out.append(self._form_pending(timed_out=False))
        return out

    def expire(self, now: float) -> list[P.StateSample]:
        """A synced sample that has waited `sync_timeout` by the receive clock `now`."""
        if self.pending is not None and now - self.pending[1] >= self.tmap.sync_timeout:
            return [self._form_pending(timed_out=True)]
        return []

    def flush(self) -> list[P.StateSample]:
        """The sample still waiting at the end of a bag."""
        return [self._form_pending(timed_out=True)] if self.pending is not None else []

    def tick(self, now: float) -> P.StateSample:
        """A sample at a fixed-rate tick, at `now` on the receive clock."""
        return self._form(now, now)

    def reset(self) -> None:
        """A new episode starts at the next sample (nothing changes before the episode's first
        sample: it starts one anyway)."""
        if self.step > 0:
            self.episode += 1
            self.step = 0
        self.reset_next = True

    def _episode_message(self, value) -> None:
        """The episodes topic's message: its number, or (Empty, Bool) whether it resets."""
        if self.tmap.episodes.kind == "number":
            if value != self.episode:
                self.episode, self.step, self.reset_next = value, 0, True
        elif value:
            self.reset()

    def _take(self, src: FieldSource, value, stamp: float | None, received: float) -> None:
        ok = False
        if isinstance(value, FieldProblem):
            self.problems.note(src.name, value.code, f"{src.topic}: {value.detail}")
        else:
            want = self.shapes.get(src.name) if src.name != "action" else None
            if want is not None and value.shape != tuple(want):
                detail = (
                    f"{src.topic}: {src.topic} ({src.type}) {src.path.text} gives shape "
                    f"{list(value.shape)}, the model's is {list(want)}"
                )
                self.problems.note(src.name, BAD_LENGTH, detail)
            else:
                ok = True
        if not ok:
            value = self._missing(src.name)
        self.latest[src.name] = _Latest(value, stamp, received, True, ok)

    def _missing(self, name: str) -> np.ndarray:
        shape = self.shapes.get(name)
        return np.full(tuple(shape), np.nan) if shape is not None else np.array(np.nan)

    # ------------------------------------------------------------------------------ forming
    def _complete(self) -> bool:
        t = self.pending[0]
        for src in self.synced:
            got = self.latest.get(src.name)
            if got is None or not _fits(got, t):
                return False
        return True

    def _form_pending(self, timed_out: bool) -> P.StateSample:
        t, received = self.pending
        self.pending = None
        return self._form(t, received, synced=True, timed_out=timed_out)

    def _value(self, src: FieldSource, t: float, received: float, synced: bool, timed_out: bool):
        got = self.latest.get(src.name)
        if got is None:
            self.problems.note(src.name, NO_MESSAGE, f"no message on {src.topic} yet")
            return self._missing(src.name)
        if not got.ok:
            return got.value
        if synced and src.name in self.synced_names and not _fits(got, t):
            if timed_out:
                self.problems.note(
                    src.name, SYNC_TIMEOUT,
                    f"no message on {src.topic} stamped {t:.9f} within "
                    f"{self.tmap.sync_timeout} s of the trigger",
                )  # fmt: skip
            return self._missing(src.name)
        if src.max_age is not None:
            header_clock = self.tmap.stamp == "header" and got.stamp is not None
            age = (t - got.stamp) if header_clock else (received - got.received)
            if age > src.max_age:
                self.problems.note(
                    src.name, STALE,
                    f"the latest message on {src.topic} is {age:.3f} s old (max_age "
                    f"{src.max_age} s)",
                )  # fmt: skip
                return self._missing(src.name)
        return got.value

    def _form(self, t: float, received: float, synced=False, timed_out=False) -> P.StateSample:
        fields = {src.name: self._value(src, t, received, synced, timed_out) for src in self.direct}
        for src in self.derived:
            if self.reset_next or src.previous not in self.previous:
                fields[src.name] = fields[src.previous]
            else:
                fields[src.name] = self.previous[src.previous]
        for src in self.derived:
            self.previous[src.previous] = fields[src.previous]
        action = None
        if self.tmap.action is not None:
            if self.tmap.action.name in self.latest:
                action = self._value(self.tmap.action, t, received, synced, timed_out)
        if not math.isfinite(t):
            t = received
        sample = P.StateSample(
            env=self.tmap.env,
            episode=self.episode,
            step=self.step,
            seq=self.seq,
            t=float(t),
            fields=fields,
            action=action,
            reset=self.reset_next,
        )
        self.step += 1
        self.seq += 1
        self.samples += 1
        self.reset_next = False
        for name, got in self.latest.items():
            # a synchronised sample uses up the messages of its stamp; one it found missing
            # (another stamp: a later trigger's) stays for the sample of that stamp
            if not synced or name not in self.synced_names or _fits(got, t):
                got.fresh = False
        return sample


def _fits(got: _Latest, t: float) -> bool:
    """A synchronised sample of stamp `t` takes this latest message: not used by a sample
    yet, and of its stamp."""
    return got.fresh and not abs(got.stamp - t) > STAMP_TOLERANCE


def state_message(sample: P.StateSample) -> dict:
    """The `cep/<env>/state` map of a sample (what the node records and forwards)."""
    return P.state_message(
        sample.env, sample.episode, sample.step, sample.seq, sample.fields,
        t=sample.t, action=sample.action, reset=sample.reset,
    )  # fmt: skip
