"""Replay a recorded stream of state samples through the engine (docs/protocol.md, "Replay").

Input: an MCAP recording of the daemon (its state channels), or JSON Lines: one
`cep/<env>/state` map per line, arrays as lists, null for missing data. Both are untrusted:
a malformed line is reported with its line number and skipped, the rest still processed; a
recording cut short or damaged is read as far as it can be (`recording.scan`), and its
`ReplayStats.damage` says what was skipped.
Output: one JSON line per feedback, the keys of the feedback message (the conformance
interface: the daemon sends the same feedback for the same samples).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ..engine import Supervisor
from ..lang import Model
from . import protocol as P
from .answer import Result
from .intake import decode_batch, decode_states, sample_columns
from .keys import STATE_KINDS, Keys, kind_of
from .recording import Damage, message_counts, read_messages
from .session import Session

#: how many input lines are evaluated together (micro-batched across environments)
CHUNK = 512
#: the longest JSON Lines line read (four times the largest message the daemon takes by
#: default, for the text form of its arrays); a longer one is too_large, skipped unread
MAX_LINE = 4 * P.Limits().max_message_bytes


class ReplaySetupError(ValueError):
    """What the replay was asked for cannot be set up (e.g. a timeline view that is not
    installed): raised before any state is read."""


@dataclass
class ReplayStats:
    lines: int = 0
    samples: int = 0
    feedback: int = 0
    rejected: int = 0
    gaps: int = 0
    seconds: float = 0.0
    terminations: dict = field(default_factory=dict)
    damage: Damage = field(default_factory=Damage)  # what of a recording could not be read


def _json(raw: bytes):
    """A line's JSON value, or the ProtocolError that says why it is none."""
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        return P.ProtocolError(P.NOT_JSON, f"not UTF-8 text (byte {exc.start + 1})")
    except json.JSONDecodeError as exc:
        return P.ProtocolError(P.NOT_JSON, f"not JSON: {exc.msg} at column {exc.colno}")
    except RecursionError:
        return P.ProtocolError(P.NOT_JSON, "not JSON this supervisor reads: nested too deep")


def read_jsonl(path: Path) -> Iterator[tuple[int, str | None, object, None]]:
    """(line number, None: no key, its JSON value or the ProtocolError that says why it has
    none, no log time) for every non-blank line."""
    with open(path, "rb") as fh:
        for lineno, line in enumerate(_lines(fh), start=1):
            if line is None:
                too_long = P.ProtocolError(P.TOO_LARGE, f"a line longer than {MAX_LINE:,} bytes")
                yield lineno, None, too_long, None
            elif line.strip():
                yield lineno, None, _json(line), None


def _lines(fh) -> Iterator[bytes | bytearray | None]:
    """Each line of a binary file, read a MiB at a time; None for one longer than MAX_LINE
    (the rest of it read and dropped: a line never takes much more than MAX_LINE)."""
    piece = 1 << 20
    while line := fh.readline(piece):
        if line.endswith(b"\n"):
            yield line
            continue
        held: bytearray | None = bytearray(line)
        while line and not line.endswith(b"\n"):
            line = fh.readline(piece)
            if held is not None:
                held += line
                if len(held) > MAX_LINE:
                    held = None
        yield held


def read_mcap(
    path: Path, prefix: str = "cep", damage: Damage | None = None, since: int = 0
) -> Iterator[tuple[int, str, bytes, int]]:
    """(message number, where it came: `<env>` or `batch/<group>`, its payload, log time in
    ns) for every state in a daemon recording (`since`: from that sequence number on). What
    of a damaged recording cannot be read is skipped and told in `damage`."""
    keys = Keys(prefix)
    messages = read_messages(path, damage, since)
    for number, (topic, log_time, payload) in enumerate(messages, start=1):
        if kind_of(topic) in STATE_KINDS:
            yield number, keys.where(topic), payload, log_time


class Pace:
    """Holds each input back until it is due at the recorded pace (`--realtime`): by its log
    time in an MCAP recording; in JSON Lines by the sample's own time `t` (or step x dt),
    on a clock per environment. Where `t` goes back at a new episode or a reset (it restarts
    with each episode), the clock goes on from one tick after the sample before."""

    def __init__(self, dt: float):
        self.dt = dt
        self.started = time.perf_counter()
        self.first: float | None = None
        self.clocks: dict[str, tuple[int, float, float]] = {}  # env -> (episode, base, last t)

    def due(self, item: P.StateSample | None, log_time_ns: int | None) -> float:
        """When `item` is due, in seconds of the recording."""
        if log_time_ns is not None:
            return log_time_ns / 1e9
        t = item.t if item.t is not None else item.step * self.dt
        env = str(item.env)
        base = 0.0
        if env in self.clocks:
            episode, base, last = self.clocks[env]
            if (item.episode != episode or item.reset) and t <= last:
                base += last + self.dt - t
        self.clocks[env] = (item.episode, base, t)
        return base + t

    def wait(self, item, log_time_ns: int | None = None) -> None:
        at = self.due(item, log_time_ns)
        self.first = at if self.first is None else self.first
        delay = (at - self.first) - (time.perf_counter() - self.started)
        if delay > 0:
            time.sleep(delay)


def mcap_state_count(path: Path) -> int | None:
    """How many states `read_mcap` will yield, from the file's summary (None without one)."""
    counts = message_counts(path)
    if not counts:
        return None
    return sum(n for topic, n in counts.items() if kind_of(topic) in STATE_KINDS)


def jsonl_state_count(path: Path) -> int | None:
    """How many lines a JSON Lines replay reads (its lines that are not blank), or None
    where the file cannot be read."""
    try:
        with open(path, "rb") as fh:
            return sum(1 for line in fh if line.strip())
    except OSError:
        return None


def replay(
    model: Model,
    source: Path | None,
    out=None,
    *,
    items: Iterable[tuple[int, str | None, object, int | None]] | None = None,
    events_out=None,
    realtime: bool = False,
    on_error=None,
    progress=None,
    rrd: Path | None = None,
    prefix: str = "cep",
    view: str | None = None,
    backend: str | None = None,
    trust_model: bool = True,
    session: Session | None = None,
    limits: P.Limits | None = None,
) -> ReplayStats:
    """Run `source` through a fresh engine; write feedback lines to the file object `out`,
    and with `rrd` the Rerun timeline of what was judged (timeline.py). Without
    `trust_model` (a model read from the recording itself), the model's own timeline view
    may only be an installed one. `items` replays states from elsewhere (a ROS 2 bag's
    samples) instead of reading `source`, in the form `read_mcap` and `read_jsonl` yield: (number,
    the environment of its key or None, the state's msgpack bytes or map or why it is none,
    log time in ns or None), numbered as `on_error` reports them; a state may also be a
    `StateSample` an adapter formed itself (`intake.sample_columns` takes it). `session`
    judges instead of a fresh engine (a daemon that resumes runs its recording's tail through
    its own, with no `out`), with the daemon's `limits`."""
    if session is None:
        session = Session(Supervisor(model, n_envs=1, backend=backend))
    timeline = None
    if rrd is not None:
        from .timeline import Timeline, load_view  # Rerun only when asked for

        try:
            shown = load_view(view, model, trust_model)
        except ValueError as exc:
            raise ReplaySetupError(str(exc)) from None
        timeline = Timeline(model, path=rrd, view=shown)
    stats = ReplayStats()
    started = time.perf_counter()
    pace = Pace(model.dt) if realtime else None

    def flush(chunk: list[tuple[int, str | None, object]]) -> None:
        """Evaluate the chunk's states and report everything in line order (a line that is no
        state among them, too)."""
        states = [(key, data) for _, key, data in chunk if not isinstance(data, P.ProtocolError)]
        if states and all(isinstance(data, P.StateSample) for _, data in states):
            columns = sample_columns([data for _, data in states])  # an adapter's own
        else:
            columns = decode_states(states, limits)
        stats.samples += len(states) - len(columns.errors)
        results = iter(session.admit(columns).results)
        for lineno, _, data in chunk:
            if isinstance(data, P.ProtocolError):
                _emit(lineno, Result(error=data))
            else:
                _emit(lineno, next(results))

    def _emit(lineno: int, result: Result) -> None:
        for warning in result.warnings:
            stats.gaps += 1
            if on_error:
                on_error(lineno, warning)
        if result.error is None and result.feedback is None:
            return  # a warning alone
        if result.error is not None:
            stats.rejected += 1
            if on_error:
                on_error(lineno, result.error)
            return
        stats.feedback += 1
        fb = result.feedback
        if fb["terminate"]:
            stats.terminations[fb["terminate"]] = stats.terminations.get(fb["terminate"], 0) + 1
        if out is not None:
            out.write(json.dumps(fb, separators=(",", ":")) + "\n")
        if events_out is not None:
            for ev in result.events:
                events_out.write(json.dumps(ev, separators=(",", ":")) + "\n")
        if timeline is not None and result.sample is not None:
            timeline.log(result.sample, fb, result.events)

    def batch(lineno: int, group: str, payload) -> None:
        try:
            answer = session.admit(decode_batch(payload, group, limits))
        except P.ProtocolError as err:
            return _emit(lineno, Result(error=err))
        except Exception as exc:  # noqa: BLE001 - this batch's problem, not the file's
            return _emit(lineno, Result(error=P.internal_error(exc)))
        stats.samples += len(answer.columns)
        for err in answer.reported():
            gap = err.code == P.SEQ_GAP
            _emit(lineno, Result(warnings=[err]) if gap else Result(error=err))
        for result in answer.results:
            if result.feedback is not None:
                _emit(lineno, Result(result.sample, result.feedback, result.events))
        return None

    chunk: list[tuple[int, str | None, object]] = []  # (line, key, state or why it is none)
    if items is None:
        mcap = source.suffix.lower() == ".mcap"
        items = read_mcap(source, prefix, stats.damage) if mcap else read_jsonl(source)
    for lineno, where, data, log_time in items:
        stats.lines += 1
        if progress:
            progress(stats.lines)
        if where is not None and where.startswith("batch/"):
            flush(chunk)
            chunk = []
            if pace is not None:
                pace.wait(None, log_time)
            batch(lineno, where[len("batch/") :], data)
            continue
        if pace is not None and not isinstance(data, P.ProtocolError):
            flush(chunk)  # what is held back goes out first, in its order
            chunk = []
            row = None
            if log_time is None:  # JSON Lines: by the sample's own time
                one = decode_states([(where, data)])
                row = None if one.errors else one.row(0)
            if row is not None or log_time is not None:
                pace.wait(row, log_time)
        chunk.append((lineno, where, data))
        if len(chunk) >= CHUNK:
            flush(chunk)
            chunk = []
    flush(chunk)
    if timeline is not None:
        timeline.close()
    stats.seconds = time.perf_counter() - started
    return stats


def print_error(lineno: int, err: P.ProtocolError, stream=None) -> None:
    stream = sys.stderr if stream is None else stream
    where = f"line {lineno}" + (f" (seq {err.seq})" if err.seq is not None else "")
    kind = "warning" if err.code == P.SEQ_GAP else "error"
    stream.write(f"{where}: {kind}: {err.code}: {err.detail}\n")
