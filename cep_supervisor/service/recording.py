"""MCAP recordings of what passes through the daemon: one channel per key expression, the
msgpack payloads as they were on the wire, with their log times (docs/protocol.md)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from . import protocol as P

PROFILE = "cep-supervisor"
ENCODING = "msgpack"


class Recorder:
    """Writes messages to an MCAP file; safe to call from several threads."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="cep-supervisor")
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.count = 0

    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        now = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self._closed:
                return
            channel = self._channels.get(topic)
            if channel is None:
                channel = self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=ENCODING, schema_id=0
                )
            self._writer.add_message(
                channel, log_time=now, data=payload, publish_time=now, sequence=self.count
            )
            self.count += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            if not self._closed:
                self._writer.add_metadata(name, data)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._fh.close()


def read_messages(path: str | Path) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time in ns, payload) of every message, in log-time order."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            yield channel.topic, message.log_time, message.data


def message_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic, from the file's summary (no message is read); empty if the file
    has no statistics record."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or summary.statistics is None:
        return {}
    counts: dict[str, int] = {}
    for channel_id, count in summary.statistics.channel_message_counts.items():
        topic = summary.channels[channel_id].topic
        counts[topic] = counts.get(topic, 0) + count
    return counts


MODEL_METADATA = "cep-supervisor/model"  # name, sha256, text of the model that judged


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP file, by name."""
    with open(path, "rb") as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


def topic_kind(topic: str) -> str:
    """The last segment of a key expression: state, feedback, events or errors."""
    return topic.rsplit("/", 1)[-1]


def decoded(path: str | Path, kind: str) -> Iterator[tuple[str, object]]:
    """(topic, decoded payload) of the messages of one kind (e.g. "feedback")."""
    for topic, _t, payload in read_messages(path):
        if topic_kind(topic) == kind:
            yield topic, P.unpack(payload)
