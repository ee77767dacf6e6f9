"""MCAP recordings of what passes through the daemon: one channel per key expression, the
msgpack payloads as they were on the wire, with their log times (docs/protocol.md).

The recorder finishes a chunk at least every `flush_every` seconds and hands it to the
operating system, so that a daemon killed without warning (`kill -9`, a crash) loses at most
that last second; the file then has no summary, and the readers here
read it record by record (`scan`) instead of by its index. A recording is untrusted input:
`scan` reads every complete message it can find, skips what is damaged (a chunk whose CRC or
compression is wrong, a record cut short, bytes that are no record) and says how much
(`Damage`), bounds what it decompresses, and raises `RecordingError` (a one-line message)
only for a file that is no MCAP recording at all.

A flush is no fsync: what was handed to the operating system survives the process being
killed, not a power loss or a crash of the operating system before it wrote the file out.
"""

from __future__ import annotations

import logging
import mmap
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from . import protocol as P
from .keys import kind_of

log = logging.getLogger("cep_supervisor.recording")

PROFILE = "cep-supervisor"
ENCODING = "msgpack"
MAGIC = b"\x89MCAP0\r\n"
MAX_RECORD = 1 << 30  # a record longer than this is damage, not data
MAX_CHUNK = 256 << 20  # the most bytes one chunk may decompress to (a zstd bomb is refused)
MAX_RATIO = 100  # and the most it may grow by, past its first MiB (what the recorder's
_FREE_GROWTH = 1 << 20  # zstd chunks of msgpack do is far below that)
# the search for a sound chunk after damage checks candidates (their CRC) for at most this
# many bytes per byte of the file, and this many more, then gives the rest up as damage: so
# that a file crafted to hold a chunk's opcode at every few bytes is read in linear time
_SEARCH_PER_BYTE, _SEARCH_FREE = 2, 64 << 20


class Recorder:
    """Writes messages to an MCAP file; safe to call from several threads. A chunk is
    finished and flushed to the file at least every `flush_every` seconds (None: only when it
    is full, and at `close`). A write that fails (a full disk) stops the recording, logged
    once; what calls it goes on."""

    def __init__(self, path: str | Path, flush_every: float | None = 1.0):
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="cep-supervisor")
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._dirty = False  # messages since the last flush
        self.count = 0
        self.error: str | None = None
        self._done = threading.Event()
        self._flusher = None
        if flush_every:
            self._flusher = threading.Thread(
                target=self._flush_every, args=(flush_every,), name="cep-recorder", daemon=True
            )
            self._flusher.start()

    def _flush_every(self, seconds: float) -> None:
        while not self._done.wait(seconds):
            self.flush()

    def _failed(self, exc: OSError) -> None:
        self._closed = True
        self.error = str(exc)
        log.error("the recording %s stopped: %s", self.path, exc)

    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        now = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self._closed:
                return
            try:
                channel = self._channels.get(topic)
                if channel is None:
                    channel = self._channels[topic] = self._writer.register_channel(
                        topic=topic, message_encoding=ENCODING, schema_id=0
                    )
                self._writer.add_message(
                    channel, log_time=now, data=payload, publish_time=now, sequence=self.count
                )
            except OSError as exc:
                self._failed(exc)
                return
            self.count += 1
            self._dirty = True

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            if not self._closed:
                try:
                    self._writer.add_metadata(name, data)
                except OSError as exc:
                    self._failed(exc)

    def flush(self) -> None:
        """Finish the chunk in progress and hand it to the operating system."""
        with self._lock:
            if self._closed or not self._dirty:
                return
            try:
                self._writer.flush()
            except OSError as exc:
                self._failed(exc)
            self._dirty = False

    def close(self) -> None:
        self._done.set()
        with self._lock:
            if self._closed:
                if not self._fh.closed:
                    self._fh.close()
                return
            self._closed = True
            try:
                self._writer.finish()
            except OSError as exc:
                self.error = str(exc)
                log.error("the recording %s could not be finished: %s", self.path, exc)
            self._fh.close()


# ----------------------------------------------------------------------------- reading
class RecordingError(Exception):
    """A file that is no MCAP recording at all (its message is one line)."""


@dataclass
class Damage:
    """What a read of a recording found damaged and skipped."""

    skipped_bytes: int = 0  # bytes that were no readable record
    skipped_chunks: int = 0  # chunks whose CRC or compression was wrong, or too large
    orphans: int = 0  # messages of a channel whose declaration was in a damaged part
    cut: bool = False  # the file ends before its footer: a recording cut short
    searched_bytes: int = 0  # bytes read to check candidate chunks after damage
    search_budget: int | None = None  # (set by `scan`: the most `searched_bytes` may reach)
    problems: list[str] = field(default_factory=list)  # what and where, one line each

    def __bool__(self) -> bool:
        return bool(self.skipped_bytes or self.skipped_chunks or self.orphans or self.cut)

    def summary(self) -> str:
        """One line: what was skipped."""
        parts = []
        if self.cut:
            parts.append("the file ends before its summary (cut short)")
        if self.skipped_chunks:
            parts.append(f"{self.skipped_chunks} damaged chunk(s) skipped")
        if self.skipped_bytes:
            parts.append(f"{self.skipped_bytes:,} byte(s) that are no record skipped")
        if self.orphans:
            parts.append(f"{self.orphans} message(s) of channels declared in a damaged part")
        return "; ".join(parts) or "undamaged"

    def note(self, problem: str) -> None:
        if len(self.problems) < 20:
            self.problems.append(problem)


def _decompress(chunk: Chunk) -> bytes:
    """A chunk's records, its declared size and CRC checked; at most MAX_CHUNK bytes, and
    at most MAX_RATIO times its compressed size (past its first MiB)."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK:
        raise ValueError(f"it claims {size:,} bytes uncompressed (the limit is {MAX_CHUNK:,})")
    if chunk.compression and size > max(MAX_RATIO * len(chunk.data), _FREE_GROWTH):
        raise ValueError(f"it claims {size:,} bytes uncompressed from {len(chunk.data):,} "
                         f"(more than {MAX_RATIO} times as many)")  # fmt: skip
    if chunk.compression == "zstd":
        import zstandard

        with zstandard.ZstdDecompressor().stream_reader(BytesIO(chunk.data)) as reader:
            data = reader.read(size + 1)  # (one byte more than it claims: a lie shows)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unknown compression {chunk.compression!r}")
    if len(data) != size:
        raise ValueError(f"it decompresses to {len(data):,} bytes, not the {size:,} it claims")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("its CRC does not match")
    return data


def _chunk_records(data: bytes) -> Iterator:
    """The channel, schema and message records of a chunk's data, one at a time (a chunk of
    many small records is never held as objects all at once); ValueError at a record that
    runs past its end, after the sound ones before it."""
    stream = ReadDataStream(BytesIO(data))
    while stream.count < len(data):
        opcode, length = stream.read1(), stream.read8()
        if length > len(data) - stream.count:
            raise ValueError("a record inside it runs past its end")
        start = stream.count
        record = None
        if opcode == Opcode.CHANNEL:
            record = Channel.read(stream)
        elif opcode == Opcode.MESSAGE:
            record = Message.read(stream, length)
        elif opcode == Opcode.SCHEMA:
            record = Schema.read(stream)
        rest = length - (stream.count - start)
        if rest < 0:
            raise ValueError("a record inside it is longer than it says")
        stream.read(rest)
        if record is not None:
            yield record


_HEADER = struct.Struct("<BQ")
_KNOWN = {int(op) for op in Opcode}


def scan(path: str | Path, damage: Damage | None = None, messages: bool = True) -> Iterator:
    """Every channel, schema, metadata and (with `messages`) message record of an MCAP file,
    in file order, read record by record without its index: a file cut short or damaged
    gives what is readable, and `damage` says what was skipped. A damaged record is skipped
    by searching on for the next chunk whose CRC checks. RecordingError for a file that is
    not MCAP at all (empty, or other bytes than MCAP's magic at its start)."""
    damage = Damage() if damage is None else damage
    path = Path(path)
    try:
        size = path.stat().st_size
        fh = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    with fh:
        if size < len(MAGIC) or fh.read(len(MAGIC)) != MAGIC:
            what = "it is empty" if size == 0 else "it does not start with MCAP's magic bytes"
            raise RecordingError(f"{path}: not an MCAP recording ({what})")
        damage.search_budget = _SEARCH_PER_BYTE * size + _SEARCH_FREE
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            yield from _records(data, size, damage, messages)


def _records(data, size: int, damage: Damage, messages: bool) -> Iterator:
    pos = len(MAGIC)
    while True:
        if pos == size:
            damage.cut = True
            damage.note(f"byte {pos:,}: the file ends before its footer")
            return
        if pos + _HEADER.size > size:
            damage.cut = True
            damage.skipped_bytes += size - pos
            damage.note(f"byte {pos:,}: the file ends inside a record")
            return
        opcode, length = _HEADER.unpack_from(data, pos)
        body_at, end = pos + _HEADER.size, pos + _HEADER.size + length
        problem = None
        if opcode not in _KNOWN and opcode < 0x80:  # (0x80 and up: private records)
            problem = f"opcode {opcode:#x} is no MCAP record"
        elif length > MAX_RECORD:
            problem = f"a record of {length:,} bytes (the limit is {MAX_RECORD:,})"
        elif end > size:
            problem = f"a record of {length:,} bytes runs past the end of the file"
        if problem is None:
            if opcode in (Opcode.FOOTER, Opcode.DATA_END):
                return  # the data section is complete (the summary after it repeats it)
            try:
                yield from _record(opcode, data[body_at:end], damage, messages, pos)
            except _Unreadable as exc:
                problem = str(exc)
            else:
                pos = end
                continue
        found = _next_chunk(data, pos + 1, size, damage)
        if found is None:
            damage.cut = damage.cut or end > size
            damage.skipped_bytes += size - pos
            damage.note(f"byte {pos:,}: {problem}; nothing readable after it")
            return
        damage.skipped_bytes += found - pos
        damage.note(f"byte {pos:,}: {problem}; skipped to the chunk at byte {found:,}")
        pos = found


class _Unreadable(Exception):
    """A record that does not parse: skipped."""


def _record(opcode: int, body: bytes, damage: Damage, messages: bool, pos: int) -> Iterator:
    stream = ReadDataStream(BytesIO(body))
    try:
        if opcode == Opcode.CHUNK:
            chunk = Chunk.read(stream)
        elif opcode == Opcode.CHANNEL:
            record = Channel.read(stream)
        elif opcode == Opcode.SCHEMA:
            record = Schema.read(stream)
        elif opcode == Opcode.METADATA:
            record = Metadata.read(stream)
        elif opcode == Opcode.MESSAGE:
            record = Message.read(stream, len(body))
        else:
            return  # indexes, statistics, attachments, the header: nothing to replay
    except Exception as exc:  # noqa: BLE001 - the record's bytes are not what it says
        raise _Unreadable(
            f"a {Opcode(opcode).name.lower()} record does not parse ({exc})"
        ) from None
    if opcode != Opcode.CHUNK:
        if messages or opcode != Opcode.MESSAGE:
            yield record
        return
    if not messages:  # (declarations in a chunk go with its messages)
        return
    try:
        yield from _chunk_records(_decompress(chunk))
    except Exception as exc:  # noqa: BLE001 - a damaged chunk: the next one may be sound
        damage.skipped_chunks += 1
        damage.note(f"byte {pos:,}: a chunk skipped: {exc}")


_CHUNK_HEAD = struct.Struct("<QQQII")  # start and end time, uncompressed size, CRC, and
# the length of the compression's name, which the length of the records follows


def _next_chunk(data, start: int, size: int, damage: Damage) -> int | None:
    """The offset of the next chunk record at or after `start` whose layout holds (its
    parts' lengths add up to the record's, read in place) and whose CRC checks: where reading
    goes on after damage. Checking CRCs reads at most `damage.search_budget` bytes in all;
    past it, None (the rest is given up as damage)."""
    at = start
    head = _HEADER.size + _CHUNK_HEAD.size
    while True:
        at = data.find(b"\x06", at, size)
        if at < 0 or at + head > size:
            return None
        _, length = _HEADER.unpack_from(data, at)
        end = at + _HEADER.size + length
        if length <= MAX_RECORD and end <= size and _chunk_layout_holds(data, at, end):
            budget = damage.search_budget
            if budget is not None and damage.searched_bytes + length > budget:
                damage.note(f"byte {at:,}: the search for a sound chunk gave up after "
                            f"{damage.searched_bytes:,} bytes")  # fmt: skip
                return None
            damage.searched_bytes += length
            try:
                chunk = Chunk.read(ReadDataStream(BytesIO(data[at + _HEADER.size : end])))
                if chunk.uncompressed_crc and _decompress(chunk) is not None:
                    return at
            except Exception:  # noqa: BLE001 - not a chunk after all
                pass
        at += 1


def _chunk_layout_holds(data, at: int, end: int) -> bool:
    """Whether the chunk record at `at` (ending at `end`) is laid out as one: its
    compression's name and records fill it exactly."""
    body = at + _HEADER.size
    *_, name = _CHUNK_HEAD.unpack_from(data, body)
    records_at = body + _CHUNK_HEAD.size + name
    if records_at + 8 > end:
        return False
    (records,) = struct.unpack_from("<Q", data, records_at)
    return records_at + 8 + records == end


def read_messages(
    path: str | Path, damage: Damage | None = None, since: int = 0
) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time in ns, payload) of every message, in the order they were written
    (the daemon writes them as it handles them); `damage` says what could not be read. With
    `since`, only the messages from that sequence number on (the recorder numbers its
    messages 0, 1, ...: those written after it had written `since` of them)."""
    damage = Damage() if damage is None else damage
    topics: dict[int, str] = {}
    for record in scan(path, damage):
        if isinstance(record, Channel):
            topics[record.id] = record.topic
        elif isinstance(record, Message) and record.sequence >= since:
            topic = topics.get(record.channel_id)
            if topic is None:
                damage.orphans += 1
                continue
            yield topic, record.log_time, record.data


def message_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic, from the file's summary (no message is read); empty if the file
    has no statistics record, or no readable summary."""
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - a recording cut short has none
        return {}
    if summary is None or summary.statistics is None:
        return {}
    counts: dict[str, int] = {}
    for channel_id, count in summary.statistics.channel_message_counts.items():
        topic = summary.channels[channel_id].topic
        counts[topic] = counts.get(topic, 0) + count
    return counts


MODEL_METADATA = "cep-supervisor/model"  # name, sha256, text of the model that judged
RECORDING_METADATA = "cep-supervisor/recording"  # id: what a snapshot names it by


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP file, by name (read without its index: a recording
    cut short has them too)."""
    return {m.name: dict(m.metadata) for m in scan(path, messages=False) if isinstance(m, Metadata)}


def recover(source: str | Path, target: str | Path) -> tuple[int, Damage]:
    """Write every readable message and metadata record of `source` (a recording cut short
    or damaged) to a new, complete recording `target`. Returns (messages written, damage)."""
    if Path(source).resolve() == Path(target).resolve():
        raise RecordingError(f"{target}: recover writes another file than it reads")
    damage = Damage()
    records = scan(source, damage)
    first = next(records, None)  # (RecordingError here, before the target exists)
    written = 0
    with open(target, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="cep-supervisor recover")
        channels: dict[int, int] = {}  # source channel id -> target's
        stream = records if first is None else _chained(first, records)
        for record in stream:
            if isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Channel):
                if record.id not in channels:
                    channels[record.id] = writer.register_channel(
                        topic=record.topic,
                        message_encoding=record.message_encoding,
                        schema_id=0,
                        metadata=dict(record.metadata),
                    )
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    damage.orphans += 1
                    continue
                writer.add_message(
                    channel,
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                written += 1
        writer.finish()
    return written, damage


def _chained(first, rest):
    yield first
    yield from rest


def decoded(path: str | Path, kind: str) -> Iterator[tuple[str, object]]:
    """(topic, decoded payload) of the messages of one kind (e.g. "feedback")."""
    for topic, _t, payload in read_messages(path):
        if kind_of(topic) == kind:
            yield topic, P.unpack(payload)
