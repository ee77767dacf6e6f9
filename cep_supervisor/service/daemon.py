"""`cep-supervisor serve`: the supervisor as a Zenoh service (docs/protocol.md).

Zenoh delivers state samples into a channel of its own (no Python, no GIL, per sample), from
which an intake thread moves them to the input queue a burst at a time; batches and queries
come through callbacks into the same queue. One worker thread evaluates what is queued (the
engine is single-threaded), in micro-batches of whatever has arrived: samples of different
environments share one vectorised tick, and the samples of one environment keep their order.
Every accepted sample gets exactly one feedback; every rejected input one message on `errors`.

What the daemon holds is bounded: its queue by count and bytes, Zenoh's channel before it by
how many of the largest messages fit those bytes, the environments by `max_envs` and
`env_idle_timeout` (the session forgets idle ones). Whatever fails while it answers a
micro-batch, every input of it is still answered (`_process_guarded`). A stop answers what was
taken in before Zenoh closes (`stop`), unless a second signal or `stop_timeout` cuts it short.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import json
import logging
import math
import os
import queue
import signal
import threading
import time
import uuid
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from ..engine import Supervisor
from ..lang import Model
from . import protocol as P
from . import snapshot as S
from .intake import Columns, decode_batch, decode_states
from .keys import Keys
from .options import at_least_one, backend_option, non_negative_int, option, seconds
from .recording import (
    MODEL_METADATA,
    RECORDING_METADATA,
    Damage,
    Recorder,
    RecordingError,
    read_metadata,
)
from .replay import read_mcap, replay
from .session import Session
from .transport import ANSWER_DEFAULTS, ZenohOptions, make_config

log = logging.getLogger("cep_supervisor.daemon")


def _say(level: int, event: str, **fields) -> None:
    """A log record of the daemon: an event and its fields (JSON lines: logs.py)."""
    log.log(level, event, extra={"fields": fields})


EVENT_KINDS = ("start", "end", "new", "update", "pending", "continue", "cancel")


@dataclass
class DaemonOptions:
    """What a daemon serves and holds (`cep-supervisor serve`: the options declared here)."""

    prefix: str = option("cep", "key-expression prefix (default cep)")
    # the share of environments this daemon serves (a key-expression chunk)
    envs: str = option(
        "*", "the environments served: a key-expression chunk such as '*' or 'a$*' (default *)"
    )
    groups: str = option("*", "the batch groups served (default *)")
    record: str | None = option(None, "record everything that passes to this MCAP file")
    rerun: str | None = option(  # .rrd file of the timeline (timeline.py)
        None, "write the Rerun timeline of what is judged to this .rrd file"
    )
    rerun_url: str | None = option(
        None, "or stream it to a running Rerun viewer (rerun+http://HOST:9876/proxy)"
    )
    view: str | None = option(  # the timeline's view of the world (default: the model's)
        None, "how the timeline draws the task's world: an installed view or module:callable "
        "(default: the model's [model] view, else its 3-D fields)",
    )  # fmt: skip
    events: str = option(  # all | changes (all but `update`) | none
        "changes", "events to publish: all, all but 'update' (default), none",
        choices=["all", "changes", "none"],
    )  # fmt: skip
    # where a subscriber's link is full: drop (that subscriber misses the answer, no one
    # else waits) or block (every answer waits for that link; docs/protocol.md, "Slow
    # subscribers")
    congestion: str = option(
        "drop", "where a subscriber's link is full: drop the answer for that subscriber "
        "(default) or block every answer until it reads", choices=["drop", "block"],
    )  # fmt: skip
    # glibc's allocator keeps what it frees for the next input (`keep_freed_memory`): large
    # batches decode without faulting their columns in again; off by default, as a flood of
    # large messages then peaks about twice as high (docs/deployment.md)
    keep_freed_memory: bool = option(
        False, "keep freed memory for the next input rather than hand it back to the kernel "
        "(glibc: blocks of up to 8 MiB, 32 MiB at a heap's top): large batches decode "
        "faster, a flood of large messages peaks higher", action="store_true",
    )  # fmt: skip
    limits: P.Limits | None = None
    supervisor_id: str | None = option(
        None, "this supervisor's id (default: random)", flags=("--id",), dest="id"
    )
    # inputs held before the daemon stops taking more (and as many states again in Zenoh's
    # channel): then Zenoh's own queues fill and publishers that block (congestion control
    # BLOCK, as SupervisorClient's) wait for it
    max_queue: int = option(
        65_536, "inputs held before the daemon stops reading (back-pressure; default 65536)",
        type=at_least_one,
    )  # fmt: skip
    max_queue_bytes: int = option(  # and bytes of inputs held (payloads, decoded batches)
        256 * 1024 * 1024, "bytes of inputs held before the daemon stops reading (default "
        "268435456: 256 MiB; Zenoh's channel before the queue holds as many of the largest "
        "messages as fit)", type=at_least_one,
    )  # fmt: skip
    max_envs: int | None = option(  # environments remembered at once; new ones past: refused
        1 << 20, "environments served at once; a new one past it is refused with "
        "too_many_envs (default 1048576; 0: no limit)", type=non_negative_int,
    )  # fmt: skip
    env_idle_timeout: float | None = option(  # seconds: one silent so long is forgotten
        600.0, "seconds after which an environment that sent nothing is forgotten (default "
        "600; 0: never)", type=seconds,
    )  # fmt: skip
    stop_timeout: float | None = option(  # seconds a stop may take to answer what is queued
        None, "seconds a stop (SIGTERM, SIGINT) may take to answer what is queued; past it, or "
        "at a second signal, the rest is left and the exit status is 3 (default: no limit)",
        type=seconds,
    )  # fmt: skip
    record_flush: float = option(  # seconds between the recording's flushes
        1.0, "seconds between the recording's flushes to the file: what a crash may lose "
        "(default 1; 0: only when a chunk is full)", type=seconds,
    )  # fmt: skip
    backend: str | None = backend_option()  # the engine's executor (Supervisor)
    snapshot: str | None = option(  # the environments' state, for --resume (snapshot.py)
        None, "write every environment's state to this file (atomically) every "
        "--snapshot-every seconds and when the daemon stops; --resume starts from it",
        metavar="PATH",
    )  # fmt: skip
    snapshot_every: float = option(  # seconds between snapshots (0: only at the stop)
        10.0, "seconds between snapshots, after the one at the start (default 10; 0: only "
        "at the start and when the daemon stops)",
        type=seconds,
    )  # fmt: skip
    standby: bool = option(  # wait for the active daemon of the same --id to go, then resume
        False, "stand by: serve nothing while the daemon of this --id (another process, the "
        "active one) holds its liveliness token; once it is seen and then gone, take its "
        "place as --resume does (from the --snapshot and --record files they share)",
        action="store_true",
    )  # fmt: skip
    resume: bool = option(  # start from --snapshot (and --record's tail after it)
        False, "start from the --snapshot file (a missing one: afresh), and run the states "
        "that --record's file holds after it through the engine again, answering nothing",
        action="store_true",
    )  # fmt: skip


BURST = 4096  # the most inputs taken off a queue at once
# Fair service (docs/architecture.md, "Fair service"): a burst holds at most FAIR_SHARE
# inputs of each source (an environment's key, a batch group), in turn (a fleet of many
# environments still fills a burst), so that a backlog of one delays another by one burst;
# with 3/4 of --max-queue held, a source holding more than half of it has its newest inputs
# answered `overloaded`. A burst decodes at most DECODE_FACTOR x its payloads' bytes (a `|u1`
# array becomes float64): it takes only what fits half of --max-queue-bytes decoded.
FAIR_SHARE = 64
# a lock-step query whose environment has nothing held goes ahead of the queued streams: the
# worker answers it between chunks of at most CHUNK states (a tick of a 64-environment fleet),
# or of QUERY_CHUNK while queries went ahead in the last QUERY_WINDOW seconds (the streams'
# ticks split in smaller ones then: what they pay so that a lock-step agent waits less)
CHUNK = 64
QUERY_CHUNK = 16
QUERY_WINDOW = 0.25
MAX_PUBLISHERS = 1024  # batch groups' event publishers kept (the least recently used go)
MAX_FEEDBACK_PUBLISHERS = 4096  # environments whose streamed feedback has a publisher
PEER_BEHIND_ROUTER = (
    "this daemon is a Zenoh peer linked to a router only: agents in peer mode behind that "
    "router never reach it; run the daemon and the agents with --mode client "
    "(docs/deployment.md)"
)
# what a published answer does where a subscriber's link is full, by `--congestion` (a
# query's reply takes the query's own congestion control: Zenoh's rule)
CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
DECODE_FACTOR = 8
MIN_CHANNEL = 16  # Zenoh's channel of states holds at least this many
PROGRESS_S = 2.0  # seconds between the log lines of a stop that answers what is queued


def _glibc():
    """The C library where it is glibc (whose allocator the daemon tunes), else None."""
    global _GLIBC
    if _GLIBC is None:
        try:
            lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _GLIBC = lib if hasattr(lib, "malloc_trim") and hasattr(lib, "mallopt") else False
        except OSError:
            _GLIBC = False
    return _GLIBC or None


def _give_back_memory() -> None:
    """Return the heap's free pages to the operating system (glibc's `malloc_trim`): after
    many environments are forgotten, their memory is free but, in the middle of the heap,
    still counted as the process's until then. Nothing elsewhere."""
    gc.collect()  # (what a forgotten environment's objects were in cycles with)
    if (libc := _glibc()) is not None:
        libc.malloc_trim(0)


def keep_freed_memory() -> bool:
    """Have glibc keep freed blocks of up to `KEPT_BLOCK` in the heap, and up to `KEPT_TOP`
    free at a heap's top, for the next input to use, rather than give them back to the
    kernel at once and fault them in again page by page. Its own rule (a block over 128 KiB
    is the kernel's, until a free teaches it otherwise; the top trimmed past twice that)
    depends on the heap's layout: the columns of a 4096-environment batch, a few MiB, were
    then faulted in anew for every batch, some 330 faults and 0.6 ms of its decoding
    (docs/performance.md). The price: what is kept is the process's, and a flood of large
    messages peaks about twice as high; what the daemon frees when environments are
    forgotten still goes back (`malloc_trim`). `serve --keep-freed-memory` calls it. False
    where the C library is not glibc, or where the environment sets glibc's own
    MALLOC_MMAP_THRESHOLD_ or MALLOC_TRIM_THRESHOLD_ (the user's choice)."""
    libc = _glibc()
    if libc is None or os.environ.keys() & {"MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"}:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, KEPT_BLOCK)) and bool(
        libc.mallopt(_M_TRIM_THRESHOLD, KEPT_TOP)
    )


_GLIBC = None
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
KEPT_BLOCK = 8 << 20
KEPT_TOP = 32 << 20


class _Item:
    __slots__ = ("kind", "key", "source", "payload", "size", "columns", "query", "received",
                 "result", "answered", "recorded", "reached", "held")  # fmt: skip

    def __init__(self, kind, key, payload, query=None):
        self.kind = kind  # "state", "batch", "evaluate"
        self.key = key
        self.source = key.rpartition("/")[0]  # its line (`_hold`): the key but its last chunk
        self.payload = payload
        self.size = len(payload)  # its bytes in the queue: the payload (and a batch's columns)
        self.columns = None  # a batch decoded as it came: its Columns, or why it is bad
        self.query = query
        self.received = time.perf_counter_ns()
        self.result = None  # the session's answer, once made (a Result, or a _BatchAnswer)
        self.answered = False  # its answer (feedback or error) went out
        self.recorded = False  # it is in the recording
        self.reached = False  # it was handed to the session, which may have committed it
        self.held = False  # counted in its source's inputs held (`Daemon._held`)


def _hold(pending: dict[str, deque], items: list[_Item]) -> None:
    """Inputs taken off the queue, to their source's line (its key but its last chunk)."""
    for item in items:
        waiting = pending.get(item.source)
        if waiting is None:
            waiting = pending[item.source] = deque()
        waiting.append(item)


def take_burst(pending: dict[str, deque], budget: int) -> list:
    """The next burst of inputs from `pending` (source -> its inputs, in order; taken off
    it): up to BURST, at most FAIR_SHARE of each source in turn (a source with more left
    goes to the end of the line: one environment's samples are a tick each anyway, while a
    fleet's fill a burst); no more than decode in `budget` bytes (DECODE_FACTOR x their
    payloads; at least one). In arrival order."""
    total, share = BURST, FAIR_SHARE
    decoded = 0
    burst: list = []
    served = []
    for source, waiting in pending.items():
        took = 0
        while took < share and len(burst) < total and waiting:
            cost = DECODE_FACTOR * len(waiting[0].payload)
            if burst and decoded + cost > budget:
                break
            burst.append(waiting.popleft())
            decoded += cost
            took += 1
        if took:
            served.append(source)
        if len(burst) >= total or (burst and decoded + cost > budget):
            break
    for source in served:  # (emptied: gone; else to the end of the line)
        waiting = pending.pop(source)
        if waiting:
            pending[source] = waiting
    burst.sort(key=lambda item: item.received)
    return burst


class _BatchAnswer:
    """What the session made of a batch, and what of it is still to be sent: its rows'
    errors (each taken off once sent), its feedback, its events."""

    __slots__ = ("group", "answer", "errors", "message", "events")

    def __init__(self, group, answer, message, events):
        self.group, self.answer, self.message, self.events = group, answer, message, events
        self.errors = deque(answer.reported())


class Daemon:
    def __init__(
        self,
        model: Model,
        zenoh_options: ZenohOptions | None = None,
        options: DaemonOptions | None = None,
    ):
        self.model = model
        self.opts = options or DaemonOptions()
        self.freed_memory_kept = False  # (--keep-freed-memory took: the started line says)
        self.limits = self.opts.limits or P.Limits()
        self.id = self.opts.supervisor_id or uuid.uuid4().hex[:8]
        skip = {"all": (), "changes": ("update",), "none": EVENT_KINDS}[self.opts.events]
        progress = lambda message: _say(logging.INFO, "compiling", detail=message)  # noqa: E731
        self.keys = Keys(self.opts.prefix)
        supervisor = Supervisor(model, n_envs=1, backend=self.opts.backend, progress=progress)
        idle = self.opts.env_idle_timeout
        self.session = Session(
            supervisor, skip_events=skip, max_envs=self.opts.max_envs or None,
            idle_timeout=idle if idle else None,
        )  # fmt: skip
        self.counters: Counter = self.session.counters
        self.latency_ns: deque = deque(maxlen=20000)
        if self.opts.max_queue < 1:
            raise ValueError(f"max_queue must be at least 1, got {self.opts.max_queue}")
        if self.opts.max_queue_bytes < 1:
            raise ValueError(f"max_queue_bytes must be at least 1, got {self.opts.max_queue_bytes}")
        # Zenoh's channel holds what the intake has not taken yet: as many of the largest
        # messages as the queue's bytes hold (no fewer than MIN_CHANNEL, no more than the queue)
        self.channel_size = min(
            self.opts.max_queue,
            max(MIN_CHANNEL, self.opts.max_queue_bytes // max(1, self.limits.max_message_bytes)),
        )
        # (inputs, their bytes), bounded by _in_flight and _in_bytes
        self._queue: queue.Queue = queue.Queue()
        self._queue_peak = 0  # the most inputs held at once
        self._stop = threading.Event()  # the worker ends once the queue is empty
        self._cut = threading.Event()  # a stop cut short: leave what is queued
        self._stopping = False
        self._busy = threading.Lock()  # held while the engine evaluates: one thing at a time
        self._room = threading.Condition()  # guards _in_flight and _in_bytes
        self._decoding = threading.Lock()  # held while a batch is decoded as it comes
        self._in_flight = 0  # inputs queued and not yet answered (at most max_queue)
        self._in_bytes = 0  # their bytes (`_Item.size`; at most max_queue_bytes)
        # lock-step queries have room of their own beside the queue's: a flood of states
        # that fills it does not hold them up (at most this many, of this many bytes)
        self._query_room = (
            max(16, self.opts.max_queue // 64),
            max(self.limits.max_message_bytes, self.opts.max_queue_bytes // 8),
        )
        self._queries = [0, 0]  # queries queued and their bytes (in _in_flight and _in_bytes)
        self._held: Counter = Counter()  # inputs held by source (in _in_flight): guarded by _room
        self._ahead: deque[_Item] = deque()  # lock-step queries that go ahead (`_enqueue`)
        self._ahead_at = -math.inf  # when one last went ahead (monotonic s)
        self._decode_budget = max(1, self.opts.max_queue_bytes // 2)
        self._dropped = 0  # inputs taken in and left unanswered by a stop cut short
        self._callbacks = 0  # Zenoh's callbacks under way (batches, queries): guarded by _room
        self._closed = False  # a stop took in its last input: callbacks take nothing more
        self._sweep_every = None if not idle else min(30.0, max(0.05, idle / 4))
        self._next_sweep = time.monotonic()
        if (self.opts.resume or self.opts.standby) and not self.opts.snapshot:
            raise ValueError("--resume starts from a snapshot: give its file with --snapshot")
        if self.opts.standby and not self.opts.supervisor_id:
            raise ValueError("--standby takes the place of the daemon of its --id: give both "
                             "the same --id")  # fmt: skip
        self._resuming = self.opts.resume or self.opts.standby
        self._leave_standby = threading.Event()  # a stop while it stands by
        every = self.opts.snapshot_every
        self._snapshot_every = every if self.opts.snapshot and every else None
        self._next_snapshot = math.inf
        self._snapshots = 0  # written so far
        self._recording_id = uuid.uuid4().hex  # what a snapshot names the recording by
        self._zconf = make_config(zenoh_options, defaults=ANSWER_DEFAULTS)
        # the recording and the timeline are made once Zenoh is up: a daemon that fails to
        # start leaves no file behind
        self._recorder = self._timeline = self._view = None
        if self.opts.rerun or self.opts.rerun_url:
            from .timeline import load_view  # Rerun: if asked for

            self._view = load_view(self.opts.view, model)
        self._started = time.time()
        self._congestion = CONGESTION[self.opts.congestion]
        self.z: zenoh.Session | None = None
        self._event_publishers: dict[str, zenoh.Publisher] = {}  # batch events, by key
        self._feedback_publishers: dict[str, zenoh.Publisher] = {}  # streamed feedback, by env
        self._env_events: zenoh.Publisher | None = None  # on every env's events key (matching)
        self._worker: threading.Thread | None = None
        self._intake: threading.Thread | None = None
        self._decl: list = []

    # ------------------------------------------------------------------------------ lifecycle
    def start(self) -> bool:
        """Start serving; with `standby`, once the active daemon is gone (False: stopped
        while it stood by, nothing served)."""
        keys = self.keys
        if self.opts.standby:
            self.z = zenoh.open(self._zconf)
            try:
                if not self._stand_by():
                    self.z.close()
                    return False
                self._resume()
            except BaseException:
                self.z.close()
                raise
        else:
            if self.opts.resume:  # (before Zenoh: a snapshot refused leaves nothing changed)
                self._resume()
            self.z = zenoh.open(self._zconf)
        try:
            if self.opts.record:
                if self._resuming:
                    self._set_recording_aside()
                self._recorder = Recorder(self.opts.record, flush_every=self.opts.record_flush)
                self._recorder.add_metadata(  # a recording says which model judged it
                    MODEL_METADATA,
                    {"name": self.model.name, "sha256": self.model.sha256, "text": self.model.text},
                )
                self._recorder.add_metadata(RECORDING_METADATA, {"id": self._recording_id})
            if self.opts.snapshot:  # what it holds now (resumed, or nothing), and where the
                self._write_snapshot(at_start=True)  # recording begins: a crash resumes
            if self._snapshot_every is not None:
                self._next_snapshot = time.monotonic() + self._snapshot_every
            if self._view is not None:
                from .timeline import BackgroundTimeline, Timeline

                self._timeline = BackgroundTimeline(Timeline(
                    self.model, path=self.opts.rerun, url=self.opts.rerun_url, view=self._view
                ))  # fmt: skip
        except OSError:
            if self._recorder is not None:
                self._recorder.close()
            self.z.close()
            raise
        states = self.z.declare_subscriber(
            keys.env(self.opts.envs, "state"), zenoh.handlers.FifoChannel(self.channel_size)
        )
        # not to publish on: its matching status says whether anyone listens to any
        # environment's events (`_env_events_wanted`)
        self._env_events = self.z.declare_publisher(keys.env(self.opts.envs, "events"))
        self._decl = [
            states,
            self._env_events,
            self.z.declare_subscriber(keys.batch(self.opts.groups, "state"), self._on_batch),
            self.z.declare_queryable(keys.env(self.opts.envs, "evaluate"), self._on_evaluate),
            self.z.declare_queryable(keys.status(self.id), self._on_status),
            self.z.liveliness().declare_token(keys.supervisor(self.id)),
        ]
        self._worker = threading.Thread(target=self._run, name="cep-worker", daemon=True)
        self._worker.start()
        self._intake = threading.Thread(
            target=self._take_states, args=(states.handler,), name="cep-intake", daemon=True
        )
        self._intake.start()
        config = {
            k: json.loads(self._zconf.get_json(path))
            for k, path in (
                ("listen", "listen/endpoints"),
                ("connect", "connect/endpoints"),
                ("mode", "mode"),
            )
        }
        _say(
            logging.INFO,
            "started",
            id=self.id,
            model=self.model.name,
            prefix=keys.prefix,
            envs=self.opts.envs,
            executor=self.session.sup.backend,
            executor_reason=self.session.sup.backend_reason,
            zid=str(self.z.zid()),
            freed_memory_kept=self.freed_memory_kept,
            **config,
        )
        info = self.z.info
        if (
            config["mode"] in (None, "peer")
            and not config["listen"]
            and (list(info.routers_zid()) and not list(info.peers_zid()))
        ):  # (with scouting off, a router does not forward between two peers)
            _say(logging.WARNING, "peer_behind_router", detail=PEER_BEHIND_ROUTER)
        return True

    # ------------------------------------------------------------------------------ snapshots
    def _stand_by(self) -> bool:
        """Wait until the liveliness token of this --id, once seen, is gone (the active daemon
        stopped or died: True), or a stop comes first (False)."""
        token = self.keys.supervisor(self.id)
        seen, gone = threading.Event(), threading.Event()

        def on_token(sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                if seen.is_set():
                    gone.set()
            else:
                seen.set()

        watch = self.z.liveliness().declare_subscriber(token, on_token, history=True)
        _say(logging.INFO, "standby", id=self.id, token=token, zid=str(self.z.zid()))
        try:
            while not gone.wait(0.05):
                if self._leave_standby.is_set():
                    return False
        finally:
            watch.undeclare()
        _say(logging.WARNING, "taking over", id=self.id, token=token)
        return True

    def _resume(self) -> None:
        """Hold what the snapshot holds, and then what the states recorded after it make of
        it (the tail of --record's file, answered already before the daemon died: run
        through the session again, answering nothing). A missing snapshot: afresh. A
        snapshot that cannot be read, or is another model's: SnapshotError."""
        path = Path(self.opts.snapshot)
        started = time.monotonic()
        if not path.exists():
            _say(logging.WARNING, "resume", snapshot=str(path), detail="no snapshot: afresh")
            return
        snap = S.read(path, self.model, self.session.sup.state_keys())
        S.restore(path, snap, self.session)
        replayed, skipped = 0, None
        record = Path(self.opts.record) if self.opts.record else None
        if snap.recording is not None and record is not None and record.exists():
            try:
                recorded = read_metadata(record).get(RECORDING_METADATA, {}).get("id")
            except RecordingError as exc:
                raise S.SnapshotError(f"cannot read the recording's tail: {exc}") from None
            if recorded != snap.recording["id"]:
                raise S.SnapshotError(
                    f"{path}: the snapshot was taken with another recording than {record} "
                    f"(its id {snap.recording['id']}, the file's {recorded}): its tail would "
                    "not be the states after the snapshot"
                )
            damage = Damage()
            tail = read_mcap(record, self.keys.prefix, damage, since=snap.recording["sequence"])
            replayed = replay(
                self.model,
                None,
                items=tail,
                session=self.session,
                limits=self.limits,
                prefix=self.keys.prefix,
            ).lines
            skipped = damage.summary() if damage else None
        elif snap.recording is not None:
            skipped = f"no recording {record or '(no --record)'}: the states after it are lost"
        self.counters.clear()  # (what it counts is what it answers: the tail was answered)
        _say(logging.WARNING if skipped else logging.INFO, "resumed", snapshot=str(path),
             environments=len(self.session.slots), age_s=round(time.time() - snap.written, 3),
             replayed=replayed, damage=skipped,
             seconds=round(time.monotonic() - started, 3))  # fmt: skip

    def _set_recording_aside(self) -> None:
        """The recording a resumed daemon finds at --record (its tail replayed) is kept
        beside it as `<name>.<n>.mcap` (the first n free), and a new one begins."""
        record = Path(self.opts.record)
        if not record.exists():
            return
        n = 1
        while (aside := record.with_name(f"{record.stem}.{n}{record.suffix}")).exists():
            n += 1
        record.rename(aside)
        _say(logging.INFO, "recording set aside", recording=str(record), to=str(aside))

    def _write_snapshot(self, at_start: bool = False) -> None:
        """A snapshot of what the session holds now (taken between two bursts, with the
        recording's count at that point), written beside the worker's answers; a write
        that fails is logged, and the daemon goes on (`at_start`: OSError, it does not
        start)."""
        started = time.monotonic()
        with self._busy:
            recording = None
            if self._recorder is not None and self._recorder.error is None:
                recording = {"id": self._recording_id, "sequence": self._recorder.count}
            snap = S.of_session(self.session, self.model, recording)
        try:
            size = S.write(self.opts.snapshot, snap)
        except OSError as exc:
            if at_start:
                raise
            _say(logging.ERROR, "snapshot failed", snapshot=self.opts.snapshot, detail=str(exc))
            return
        self._snapshots += 1
        _say(logging.DEBUG, "snapshot", snapshot=self.opts.snapshot, bytes=size,
             environments=len(snap.state.envs),
             seconds=round(time.monotonic() - started, 3))  # fmt: skip

    def cut(self) -> None:
        """Cut a stop short: what is still queued is left unanswered (and counted)."""
        self._cut.set()
        with self._room:
            self._room.notify_all()

    def stop(self) -> int:
        """Stop taking input, answer everything taken in (however long that takes, with its
        progress in the log, unless `cut` or `stop_timeout` cuts it short), flush the
        recording, close Zenoh. Returns how many inputs were left unanswered.

        What is taken in comes three ways: Zenoh's channel of states (the intake), batches
        and queries in Zenoh's callbacks, which queue them or, a lock-step query, answer it
        on the spot. Undeclared, Zenoh may still be running a callback, so the stop waits
        until the intake is done, nothing is queued and no callback is under way, and then
        closes the door (`_closed`) in the same step: from then on nothing more comes in,
        and Zenoh and the recording are closed under no answer being made."""
        if self._stopping:
            return 0
        self._stopping = True
        started = time.monotonic()
        for d in reversed(self._decl):  # the liveliness token first: agents see it go
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - already gone with its session
                pass
        timeout = self.opts.stop_timeout
        deadline = math.inf if timeout is None else started + timeout
        last_log = started
        _say(logging.INFO, "stopping", id=self.id, queued=self._in_flight)
        said_answering = False
        while True:  # the intake queues what Zenoh's channel holds, the worker answers it
            intake_done = self._intake is None or not self._intake.is_alive()
            with self._room:
                if intake_done and not self._in_flight and not self._callbacks:
                    self._closed = True
                    break
                answering = self._callbacks
            now = time.monotonic()
            if self._cut.is_set() or now >= deadline:
                why = "a second signal" if self._cut.is_set() else "stop_timeout"
                _say(logging.WARNING, "cut", why=why, queued=self._in_flight)
                with self._room:
                    self._closed = True
                self.cut()
                break
            if answering and not said_answering:  # (a lock-step answer under way, say)
                said_answering = True
                _say(logging.INFO, "stopping", callbacks=answering)
            if now - last_log >= PROGRESS_S:
                last_log = now
                _say(logging.INFO, "stopping", queued=self._in_flight,
                     answered=self.counters["feedback_out"])  # fmt: skip
            self._cut.wait(0.02)
        if self._intake is not None:
            self._intake.join()
        self._stop.set()
        if self._worker is not None:
            self._worker.join()
        with self._room:  # (cut short: a callback still finishes the answer it is making)
            self._room.wait_for(lambda: not self._callbacks)
        if self.opts.snapshot:  # what it holds once it answered all it took in
            self._write_snapshot()
        with self._busy:  # nothing is evaluated or answered while it closes
            for publisher in [
                *self._event_publishers.values(),
                *self._feedback_publishers.values(),
            ]:
                publisher.undeclare()
            if self._recorder is not None:
                self._recorder.close()
            if self._timeline is not None:
                self._timeline.close()
            if self.z is not None:
                self.z.close()
        unanswered = self._in_flight + self._dropped
        _say(logging.ERROR if unanswered else logging.INFO, "stopped", id=self.id,
             seconds=time.monotonic() - started, unanswered=unanswered,
             counters=dict(self.counters))  # fmt: skip
        return unanswered

    def serve_forever(self) -> int:
        """Run until SIGINT or SIGTERM; a second one cuts the stop short. Returns how many
        inputs were left unanswered. The process's own settings are this call's: the signal
        handlers, the allocator's (with `keep_freed_memory`) and the collector's freeze."""
        done = threading.Event()

        def on_signal(*_):
            if done.is_set():
                self.cut()
            done.set()
            self._leave_standby.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
        if self.opts.keep_freed_memory:
            self.freed_memory_kept = keep_freed_memory()
        if not self.start():  # (stopped while it stood by)
            return 0
        # what exists now (the model, the engine, the libraries) lives as long as the process:
        # the collector's full passes need not walk it. A burst of thousands of samples keeps
        # hundreds of thousands of young objects alive, and the full passes over everything
        # made unpacking a state take 25 us on average, 5 at the median (docs/performance.md).
        gc.collect()
        gc.freeze()
        try:
            while not done.wait(0.5):  # (a signal to a Zenoh thread is seen when this wakes)
                pass
        finally:
            unanswered = self.stop()
        return unanswered

    # ------------------------------------------------------------------------------ zenoh side
    def _take_states(self, channel) -> None:
        """Move states from Zenoh's channel to the queue, each burst in one go. A Python
        callback per sample needs the GIL per sample, and each hand-off of it cost the worker
        about 20 us a sample: more than checking and evaluating it. The intake outlives a
        failure of its own (logged and counted): without it, no state would be answered."""
        while True:
            try:
                if not self._take_burst(channel):
                    return
            except Exception:  # noqa: BLE001 - a fault here must not end the intake
                log.exception("internal error while taking states in")
                self.counters["internal_errors"] += 1

    def _take_burst(self, channel) -> bool:
        """One burst from Zenoh's channel to the queue; False once the daemon stops."""
        try:
            sample = channel.recv()  # waits without the GIL
        except zenoh.ZError:  # the subscriber is undeclared: the daemon stops
            return False
        items = [_Item("state", str(sample.key_expr), sample.payload.to_bytes())]
        size = items[0].size
        burst = min(BURST, self.opts.max_queue)
        burst_bytes = max(1, self.opts.max_queue_bytes // 4)
        closed = False
        try:
            while (
                len(items) < burst
                and size < burst_bytes
                and (sample := channel.try_recv()) is not None
            ):
                items.append(_Item("state", str(sample.key_expr), sample.payload.to_bytes()))
                size += items[-1].size
        except zenoh.ZError:  # closed while it drained: what it holds is still answered
            closed = True
        if not self._enqueue(items, size):
            self._dropped += self._drain(channel)  # a stop cut short: count what is left
            return False
        return not closed

    @staticmethod
    def _drain(channel) -> int:
        """How many states Zenoh's channel still holds (taken out, unanswered)."""
        count = 0
        try:
            while channel.try_recv() is not None:
                count += 1
        except zenoh.ZError:
            pass
        return count

    def _enter(self, counted: bool = True) -> bool:
        """A callback begins: False once a stop closed the door (an input then is counted
        as unanswered, with `counted`)."""
        with self._room:
            if self._closed:
                self._dropped += counted
                return False
            self._callbacks += 1
            return True

    def _leave(self) -> None:
        with self._room:
            self._callbacks -= 1
            self._room.notify_all()

    def _on_batch(self, sample: zenoh.Sample) -> None:
        if not self._enter():
            return
        try:
            item = _Item("batch", str(sample.key_expr), sample.payload.to_bytes())
            # decoded here, in Zenoh's thread, while the worker evaluates the batch before it
            # (the compiled tick lets go of the GIL): one batch at a time outside the queue;
            # one that comes meanwhile is decoded by the worker
            if not self._decoding.acquire(blocking=False):
                self._enqueue([item], item.size)
                return
            try:
                self._decode_ahead(item)
                self._enqueue([item], item.size)
            finally:
                self._decoding.release()
        finally:
            self._leave()

    def _decode_ahead(self, item: _Item) -> None:
        """A batch's `columns` before it is queued, their bytes counted in its size. Where
        decoding fails for another reason than the batch's own, the worker decodes it again
        and answers internal_error (`_process_guarded`)."""
        try:
            item.columns = self._decoded(item)
        except Exception:  # noqa: BLE001 - the worker's turn answers it
            log.debug("a batch failed to decode as it came", exc_info=True)
            return
        if isinstance(item.columns, Columns):
            item.size += item.columns.nbytes()

    def _decoded(self, item: _Item) -> Columns | P.ProtocolError:
        """A batch's columns, or the ProtocolError that says why it has none."""
        try:
            return decode_batch(item.payload, self.keys.group(item.key), self.limits)
        except P.ProtocolError as err:
            return err

    def _on_evaluate(self, query: zenoh.Query) -> None:
        if not self._enter():
            query.drop()
            return
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            item = _Item("evaluate", str(query.key_expr), payload, query)
            # lock-step agents wait for this answer: when nothing is queued before it, answer
            # it right here rather than hand it to the worker (a thread hop costs ~0.5 ms)
            if self._busy.acquire(blocking=False):
                try:
                    if not self._in_flight:  # nothing queued or being taken off the queue
                        self._process_guarded([item])
                        return
                finally:
                    self._busy.release()
            self._enqueue([item], item.size, query=True)
        finally:
            self._leave()

    def _enqueue(self, items: list[_Item], size: int, query: bool = False) -> bool:
        """Queue inputs (of `size` bytes in all), waiting while max_queue of them or
        max_queue_bytes are held: back-pressure, not loss (an empty queue takes anything).
        A lock-step `query` waits only for the queries' own room. False where a stop was cut
        short meanwhile: the inputs are dropped, and counted."""
        limit, byte_limit = self.opts.max_queue, self.opts.max_queue_bytes
        n = len(items)
        queries, (query_limit, query_bytes) = self._queries, self._query_room
        with self._room:
            self._room.wait_for(
                lambda: (
                    self._cut.is_set()
                    or not self._in_flight
                    or (query and queries[0] + n <= query_limit
                        and queries[1] + size <= query_bytes)
                    or (self._in_flight + n <= limit and self._in_bytes + size <= byte_limit)
                )
            )  # fmt: skip
            if self._cut.is_set():
                self._dropped += n
                return False
            self._in_flight += n
            self._in_bytes += size
            if query:
                queries[0] += n
                queries[1] += size
            self._queue_peak = max(self._queue_peak, self._in_flight)
            ahead = query and n == 1 and not self._held[items[0].source]
            held = self._held
            for item in items:
                held[item.source] += 1
                item.held = True
            if ahead:  # nothing of its source before it: it may pass the others' streams
                self._ahead.append(items[0])
        self._queue.put(([], 0) if ahead else (items, size))  # (nothing: wakes the worker)
        return True

    def _on_status(self, query: zenoh.Query) -> None:
        if not self._enter(counted=False):
            query.drop()
            return
        try:
            query.reply(query.key_expr, P.pack(self.status()))  # (QoS: the query's own)
            query.drop()
        finally:
            self._leave()

    def _reply(self, item: _Item, payload: bytes, ok: bool = True) -> None:
        """A query's answer. Its source holds it no more from before the reply goes out: the
        agent's next query may come at once, and goes ahead as this one did. A query is
        answered when it is dropped: dropped now, not when the GC gets to it."""
        if item.held:
            with self._room:
                self._release(item)
        if ok:
            item.query.reply(item.key, payload)  # (QoS: the query's own, docs/protocol.md)
        else:
            item.query.reply_err(payload)
        item.query.drop()
        item.query = None

    def status(self) -> dict:
        lat = np.array(self.latency_ns, dtype=np.float64) / 1e6
        rejected = {
            k.split(":", 1)[1]: v for k, v in self.counters.items() if k.startswith("rejected:")
        }
        return {
            "v": P.VERSION,
            "id": self.id,
            "model": self.model.name,
            "model_sha256": self.model.sha256,
            "executor": {
                "name": self.session.sup.backend,
                "reason": self.session.sup.backend_reason,
            },
            "samples_in": self.counters["samples_in"],
            "feedback_out": self.counters["feedback_out"],
            "rejected": rejected,
            "seq_gaps": self.counters["gaps"],
            "internal_errors": self.counters["internal_errors"],
            "environments": self.session.environments(),
            "environments_forgotten": self.counters["forgotten"],
            "restarted": self.counters["restarted"],
            "snapshots": self._snapshots,
            "state_bytes": self.session.state_bytes(),
            "queue": self._in_flight,
            "queue_bytes": self._in_bytes,
            "queue_peak": self._queue_peak,
            "batch_groups": len(self.session.groups),
            "event_publishers": len(self._event_publishers),
            "feedback_publishers": len(self._feedback_publishers),
            "latency_ms": {
                q: float(np.percentile(lat, int(q[1:]))) if len(lat) else None
                for q in ("p50", "p90", "p99")
            },
            "uptime_s": time.time() - self._started,
            "zid": str(self.z.zid()) if self.z is not None else None,
        }

    # ------------------------------------------------------------------------------ worker
    def _run(self) -> None:
        # what was taken off the queue and not answered yet, by source, each in its order
        # (still counted in _in_flight and _in_bytes)
        pending: dict[str, deque] = {}
        while not self._cut.is_set():
            if self._sweep_every is not None and time.monotonic() >= self._next_sweep:
                self._sweep()
            if time.monotonic() >= self._next_snapshot:
                self._write_snapshot()
                self._next_snapshot = time.monotonic() + self._snapshot_every
            if not pending:
                try:
                    items, _ = self._queue.get(timeout=0.05)
                except queue.Empty:
                    if self._stop.is_set():
                        return
                    continue
                _hold(pending, items)
            while True:  # all that is queued: a source's turn does not wait behind another's
                try:
                    items, _ = self._queue.get_nowait()
                except queue.Empty:
                    break
                _hold(pending, items)
            with self._busy:
                self._serve_ahead()
                self._shed(pending)
                burst = take_burst(pending, self._decode_budget)
                try:
                    self._process_guarded(burst)
                finally:
                    self._done(burst)

    def _serve_ahead(self) -> None:
        """Answer the lock-step queries that go ahead (`_enqueue`): at the top of the
        worker's turn and between the chunks of a burst, so that a query waits for a chunk,
        not for a burst of others' streams."""
        while self._ahead:
            item = self._ahead.popleft()
            self._ahead_at = time.monotonic()
            try:
                self._process_guarded([item])
            finally:
                self._done([item])

    def _shed(self, pending: dict[str, deque]) -> None:
        """With three quarters of --max-queue held and other sources waiting: the newest
        inputs of a source that holds more than half of it are answered `overloaded`,
        unevaluated (a flooder only slowed, by the full queue, holds everyone's streams up)."""
        if self._in_flight <= self.opts.max_queue * 3 // 4 or len(pending) < 2:
            return
        share = max(16, self.opts.max_queue // 2)
        shed: list[_Item] = []
        for waiting in pending.values():
            while len(waiting) > share:
                shed.append(waiting.pop())
        if not shed:
            return
        shed.sort(key=lambda item: item.received)
        try:
            for item in shed:
                where = self.keys.where(item.key)
                self.counters["samples_in"] += 1
                self.counters[f"rejected:{P.OVERLOADED}"] += 1
                self._error(where, P.ProtocolError(
                    P.OVERLOADED, f"the supervisor is overloaded: environment {where} has more "
                    f"than its share ({share}) of the inputs held; this one was not evaluated",
                    env=where,
                ), item)  # fmt: skip
        finally:
            self._done(shed)

    def _done(self, items: list[_Item]) -> None:
        """Inputs answered: their room in the queue goes back."""
        size = sum(item.size for item in items)
        query_items = [item for item in items if item.kind == "evaluate"]
        with self._room:
            self._in_flight -= len(items)
            self._in_bytes -= size
            for item in items:
                self._release(item)
            if query_items:
                self._queries[0] -= len(query_items)
                self._queries[1] -= sum(item.size for item in query_items)
            self._room.notify_all()

    def _release(self, item: _Item) -> None:
        """Its source holds it no more (with `_room` held)."""
        if item.held:
            item.held = False
            self._held[item.source] -= 1
            if not self._held[item.source]:
                del self._held[item.source]

    def _sweep(self) -> None:
        """Forget the environments idle past the timeout (the session's `forget_idle`)."""
        with self._busy:
            forgotten = self.session.forget_idle()
            live = {self.keys.batch(group, "events") for group in self.session.groups}
            envs = self.session.slots
            # the forgotten groups' and environments' publishers, out of the tables at once
            # (`status` counts them without waiting for this), then undeclared: an undeclare
            # lets other threads run, and `status` would see the groups gone, their
            # publishers not
            stale = [self._event_publishers.pop(k) for k in list(self._event_publishers)
                     if k not in live]  # fmt: skip
            stale += [self._feedback_publishers.pop(k) for k in list(self._feedback_publishers)
                      if k not in envs]  # fmt: skip
            for publisher in stale:
                publisher.undeclare()
        self._next_sweep = time.monotonic() + self._sweep_every
        if forgotten >= 1024:
            _give_back_memory()
            _say(logging.INFO, "forgotten", environments=forgotten, live=len(self.session.slots))

    def _process_guarded(self, items: list[_Item]) -> None:
        """`_process`, and where it fails, every input it did not answer answered on its own:
        an answer already made is sent (what of it is left), an input that reached the
        session without an answer gets an internal_error (the session may have committed it:
        evaluated again it would be a seq_repeat), and any other input is processed alone
        (an internal_error where that fails too). No input costs another its answer, and
        none is recorded twice."""
        try:
            self._process(items)
        except Exception as failure:  # noqa: BLE001 - the daemon must outlive any one input
            log.exception("internal error while processing %d items", len(items))
            self.counters["internal_errors"] += 1
            for item in items:
                if item.answered:
                    continue
                if item.result is None and item.reached:
                    self._answer_internal(item, failure)
                    continue
                try:
                    if isinstance(item.result, _BatchAnswer):
                        self._send_batch(item, item.result)
                    elif item.result is not None:
                        self._send(item, self.keys.where(item.key), item.result)
                    else:
                        self._process([item])
                except Exception as exc:  # noqa: BLE001
                    self._answer_internal(item, exc)

    def _answer_internal(self, item: _Item, exc: Exception) -> None:
        """The internal_error answer of an input the daemon failed on (as best it can)."""
        try:
            where = self.keys.where(item.key)
            err = P.ProtocolError(
                P.INTERNAL, f"the supervisor failed on this input: {type(exc).__name__}",
                env=where if item.kind != "batch" else None,
            )  # fmt: skip
            self.counters[f"rejected:{P.INTERNAL}"] += 1
            self._error(where, err, item)
        except Exception:  # noqa: BLE001 - nothing more to be done for it
            log.exception("cannot answer an input")

    def _put(self, key: str, payload: bytes) -> None:
        self.z.put(key, payload, congestion_control=self._congestion)

    def _put_feedback(self, env_key: str, key: str, payload: bytes) -> None:
        """A streamed state's feedback, through a publisher of its environment's key (half
        the cost of a `put` that names the key each time) for the first MAX_FEEDBACK_PUBLISHERS
        environments that stream; the others' through `put`. A forgotten environment's goes."""
        publishers = self._feedback_publishers
        publisher = publishers.get(env_key)
        if publisher is None and len(publishers) < MAX_FEEDBACK_PUBLISHERS:
            publisher = publishers[env_key] = self.z.declare_publisher(
                key, congestion_control=self._congestion
            )
        if publisher is None:
            self._put(key, payload)
        else:
            publisher.put(payload)

    def _record(self, key: str, payload: bytes) -> None:
        if self._recorder is not None:
            self._recorder.write(key, payload)

    def _process(self, items: list[_Item]) -> None:
        run: list[_Item] = []  # states and queries in a row: one intake, a chunk at most
        chunk = self._chunk()
        for item in items:
            if not item.recorded:  # (an input processed again alone is recorded once)
                item.recorded = True
                self._record(item.key, item.payload)
            if item.kind == "batch":
                self._states(run)
                run = []
                self._batch(item)
                self._serve_ahead()
            else:
                run.append(item)
                if len(run) >= chunk:
                    self._states(run)
                    run = []
                    self._serve_ahead()
                    chunk = self._chunk()
        self._states(run)

    def _chunk(self) -> int:
        """The most states answered before the queries that go ahead are looked at again."""
        return QUERY_CHUNK if time.monotonic() - self._ahead_at < QUERY_WINDOW else CHUNK

    def _states(self, run: list[_Item]) -> None:
        """Answer states and queries, in their order (rejected ones on errors)."""
        if not run:
            return
        where = [self.keys.where(item.key) for item in run]
        columns = decode_states([(w, item.payload) for w, item in zip(where, run, strict=True)],
                                self.limits)  # fmt: skip
        for item in run:
            item.reached = True
        answer = self.session.admit(columns)
        answer.events = self._env_events_wanted()
        results = answer.results
        for item, result in zip(run, results, strict=True):
            item.result = result
        for item, env_key, result in zip(run, where, results, strict=True):
            self._send(item, env_key, result)

    def _send(self, item: _Item, env_key: str, result) -> None:
        """A state's answer: its warnings, then its feedback (and events) or its error."""
        for warning in result.warnings:
            self._error(env_key, warning, None)
        result.warnings = []  # (sent: not again, should the rest be sent again)
        if result.error is not None:
            self._error(env_key, result.error, item)
            return
        payload = P.pack(result.feedback)
        key = self.keys.env(env_key, "feedback")
        if item.query is not None:
            self._reply(item, payload)
        else:
            self._put_feedback(env_key, key, payload)
        item.answered = True
        self._record(key, payload)
        for ev in result.events:  # the session left out the kinds not published
            event = P.pack(ev)
            self._put(self.keys.env(env_key, "events"), event)
            self._record(self.keys.env(env_key, "events"), event)
        self.latency_ns.append(time.perf_counter_ns() - item.received)
        if self._timeline is not None:
            self._timeline.submit(result.sample, result.feedback, result.events)

    def _batch(self, item: _Item) -> None:
        group = self.keys.group(item.key)
        columns = item.columns if item.columns is not None else self._decoded(item)
        item.columns = None  # (held by the answer from now on, not by the queued item)
        if isinstance(columns, P.ProtocolError):
            err = columns
            self.counters["samples_in"] += 1
            self.counters[f"rejected:{err.code}"] += 1
            self._error(self.keys.where(item.key), err, item)
            return
        item.reached = True
        answer = self.session.admit(columns)
        wanted = self._events_wanted(self.keys.batch(group, "events"))
        events = answer.batch_events() if wanted else []
        item.result = _BatchAnswer(group, answer, answer.batch_message(packed=True), events)
        self._send_batch(item, item.result)

    def _send_batch(self, item: _Item, answer: _BatchAnswer) -> None:
        """A batch's answer: its rows' errors, its feedback, its events (what of it is not
        sent yet: a fallback sends the rest, not the whole again)."""
        where = f"batch/{answer.group}"
        while answer.errors:
            self._error(where, answer.errors[0], None)
            answer.errors.popleft()
        message, events = answer.message, answer.events
        if message is not None:
            payload = P.pack_map(message)
            key = self.keys.batch(answer.group, "feedback")
            self._put(key, payload)
            self._record(key, payload)
            self.latency_ns.append(time.perf_counter_ns() - item.received)
        item.answered = True
        if events:  # like the feedback, the events of a batch travel as one message
            key = self.keys.batch(answer.group, "events")
            payload = P.pack({"v": P.VERSION, "group": answer.group, "events": events})
            self._event_publishers[key].put(payload)
            self._record(key, payload)
        if self._timeline is not None and message is not None:
            for result in answer.answer.results:  # (the rows' maps: made for the timeline)
                if result.feedback is not None:
                    self._timeline.submit(result.sample, result.feedback, result.events)

    def _env_events_wanted(self) -> bool:
        """Whether the states' events are worth making: for the recording, the timeline, or a
        subscriber of any environment's events (Zenoh's matching status, a microsecond or
        two). A lock-step sample's events cost as much to make and publish as its feedback."""
        if self.opts.events == "none":
            return False
        if self._recorder is not None or self._timeline is not None:
            return True
        return self._env_events.matching_status.matching

    def _events_wanted(self, key: str) -> bool:
        """Whether a batch's events are worth making: for the recording, the timeline, or a
        subscriber of `key` (Zenoh's matching status). A batch of thousands of environments
        has hundreds of events a tick, as costly to make as the rest of its answer."""
        publishers = self._event_publishers
        publisher = publishers.pop(key, None)  # (back in as the newest)
        if publisher is None:
            publisher = self.z.declare_publisher(key, congestion_control=self._congestion)
            while len(publishers) >= MAX_PUBLISHERS:  # the least recently used goes
                publishers.pop(next(iter(publishers))).undeclare()
        publishers[key] = publisher
        if self._recorder is not None or self._timeline is not None:
            return True
        return publisher.matching_status.matching

    def _error(self, where: str, err: P.ProtocolError, item: _Item | None) -> None:
        payload = P.pack(err.message())
        key = self.keys.env(where, "errors")
        if item is not None and item.query is not None:
            self._reply(item, payload, ok=False)
        if item is not None:
            item.answered = True
        self._put(key, payload)
        self._record(key, payload)
        _say(logging.DEBUG, "rejected", env=where, code=err.code, seq=err.seq, detail=err.detail)
