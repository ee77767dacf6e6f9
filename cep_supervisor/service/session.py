"""From states to answers: the part the daemon and replay share (docs/protocol.md, "Ordering").

A `Session` owns one `Supervisor`, maps the senders' environment ids to engine rows, checks
`seq` order per environment, and admits `intake.Columns` (whatever form the states came in)
through one path, `admit`: rows of distinct environments form a burst, the columns of one
engine tick, so that independent environments share one vectorised tick while each
environment's samples keep their order. A burst is checked in one pass (seq repeats and gaps,
field shapes, the action), evaluated in one tick, and only then committed. The answers are
those of checking and evaluating the states one at a time, in their order: a tick that fails
is tried again on each half of its burst, down to the one sample that fails, which gets its
own error, so that nothing an input holds can cost another its answer.

The session remembers an environment (its engine row, its last `seq` and episode) while it
sends; one that has sent nothing for `idle_timeout` seconds is forgotten (`forget_idle`), and
the engine's rows are compacted when many are free, so that memory follows the environments
that are live. Past `max_envs` live environments a new one is refused (too_many_envs).
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..engine import EvaluationError, Supervisor
from . import documents as D
from . import protocol as P
from .intake import Columns, stacked

log = logging.getLogger("cep_supervisor.session")

_NO_SEQ = np.iinfo(np.int64).min  # no sample accepted yet
_logged_kinds: set[type] = set()  # the unexpected exceptions of a tick already logged


def _seq_problem(seq: int, last: int, env) -> P.ProtocolError | None:
    """A repeat (to reject) or a gap (to report; the sample stands) in an environment's seq."""
    if last == _NO_SEQ or seq == last + 1:
        return None
    if seq <= last:
        return P.ProtocolError(
            P.SEQ_REPEAT, f"seq {seq} repeats or precedes the last accepted seq {last}", seq, env
        )
    return P.ProtocolError(
        P.SEQ_GAP, f"seq jumped from {last} to {seq}: {seq - last - 1} sample(s) missing", seq, env
    )


def _evaluation_problem(exc: Exception) -> str:
    """Why a tick failed, for the error of the sample it held. The engine's own checks raise
    EvaluationError or ValueError; anything else (a Python observer's KeyError) is still that
    sample's problem and not the other environments': it is named by its type, and its
    traceback logged once per type."""
    if isinstance(exc, EvaluationError | ValueError):
        return str(exc)
    if type(exc) not in _logged_kinds:
        _logged_kinds.add(type(exc))
        log.warning("a sample's evaluation raised %s", type(exc).__name__, exc_info=exc)
    return f"{type(exc).__name__}: {exc}"


class Result:
    """One row's answer: its feedback map and events, or its error; its warnings (a seq gap:
    the sample still stands); `sample`, the state it answers (made when asked for)."""

    __slots__ = ("feedback", "events", "error", "warnings", "_sample", "_columns", "_row")

    def __init__(self, sample=None, feedback=None, events=None, error=None, warnings=None, *,
                 columns: Columns | None = None, row: int = -1):  # fmt: skip
        self.feedback, self.events, self.error = feedback, events or [], error
        self.warnings = warnings or []
        self._sample, self._columns, self._row = sample, columns, row

    @property
    def sample(self) -> P.StateSample | None:
        if self._sample is None and self._columns is not None:
            if self._columns.env[self._row] is not None:
                self._sample = self._columns.row(self._row)
        return self._sample


class Answer:
    """What the session made of one `Columns`: each row's error (None: answered) and warnings,
    and the ticks that answered the accepted rows (`parts`: engine Feedback, the rows, their
    env ids and seqs). Its documents are made when asked for, from `documents.py`; the rows'
    events only where `events` (the daemon's: someone listens, records or draws them)."""

    def __init__(self, columns: Columns, counters: Counter, skip: tuple[str, ...]):
        self.columns, self._counters, self._skip = columns, counters, skip
        self.errors: list[P.ProtocolError | None] = [None] * len(columns)
        for i, err in columns.errors.items():
            self.errors[i] = err
        self.warnings: dict[int, list] = {}
        self.parts: list[tuple] = []
        self.events = True
        # the rows that are their environment's first contact with the session (None:
        # none), and those of them answered whose sample is no episode's start: their
        # feedback says `restarted`
        self.fresh: np.ndarray | None = None
        self.restarted: list[int] = []

    def reject(self, i: int, err: P.ProtocolError) -> None:
        self.errors[i] = err
        self._counters[f"rejected:{err.code}"] += 1

    @cached_property
    def results(self) -> list[Result]:
        """Each row's `Result`, in row order. A row whose documents cannot be made gets an
        internal_error; the others theirs."""
        out = [Result(error=e, warnings=self.warnings.get(i), columns=self.columns, row=i)
               for i, e in enumerate(self.errors)]  # fmt: skip
        detail = self.columns.detail
        for fb, rows, env, seq in self.parts:
            seqs = seq.tolist()
            try:
                made = D.event_maps(fb, env, self._skip) if self.events else [[] for _ in rows]
                pairs = zip(D.feedback_maps(fb, seqs, env, detail), made, strict=True)
                for i, (feedback, events) in zip(rows, pairs, strict=True):
                    out[i].feedback, out[i].events = feedback, events
            except Exception:  # noqa: BLE001 - row by row, to find whose it is
                for k, i in enumerate(rows):
                    one = D.OneRow(fb, k)
                    try:
                        (out[i].feedback,) = D.feedback_maps(one, seqs[k : k + 1], env[k : k + 1],
                                                             detail)  # fmt: skip
                        if self.events:
                            (out[i].events,) = D.event_maps(one, env[k : k + 1], self._skip)
                    except Exception as exc:  # noqa: BLE001
                        out[i].feedback, out[i].events = None, []
                        out[i].error = self.errors[i] = P.internal_error(exc, seqs[k], env[k])
                        self._counters["feedback_out"] -= 1
                        self._counters[f"rejected:{P.INTERNAL}"] += 1
        for i in self.restarted:
            if out[i].feedback is not None:
                out[i].feedback[D.RESTARTED] = True
        return out

    def reported(self) -> list[P.ProtocolError]:
        """The errors and warnings of every row, in row order (a batch's `errors`)."""
        if not self.warnings and self.errors.count(None) == len(self.errors):
            return []
        return [e for i, err in enumerate(self.errors)
                for e in (*self.warnings.get(i, ()), err) if e is not None]  # fmt: skip

    def batch_message(self, packed: bool = False) -> dict | None:
        """The `<prefix>/batch/<group>/feedback` map of the accepted rows (None: none), with
        `fired` and `active` already in msgpack with `packed` (send it with `P.pack_map`)."""
        if not self.parts:
            return None
        parts = [(fb, env, seq) for fb, _, env, seq in self.parts]
        message = D.batch_map(parts, self.columns.group, self.columns.detail, packed)
        if self.restarted:
            message[D.RESTARTED] = [self.columns.env[i] for i in sorted(self.restarted)]
        return message

    def batch_events(self) -> list[dict]:
        """The events of every accepted row, grouped by row in row order."""
        return [ev for fb, _, env, _ in self.parts
                for row in D.event_maps(fb, env, self._skip) for ev in row]  # fmt: skip


@dataclass
class SessionState:
    """What a session holds of its live environments, row i being `envs[i]` (its text): the
    last accepted seq (the least int64: none yet) and episode, the shapes its first samples fixed
    (row -> field -> shape), the batch groups' environments, and the engine's state of the
    rows (`Supervisor.snapshot`). `Session.snapshot` makes it, `Session.restore` takes it."""

    envs: list[str]
    last: np.ndarray
    episode: np.ndarray
    fixed: dict[int, dict[str, tuple]]
    groups: dict[str, list[str]]
    columns: list


class Session:
    def __init__(
        self,
        supervisor: Supervisor,
        skip_events: tuple[str, ...] = (),
        *,
        max_envs: int | None = None,
        idle_timeout: float | None = None,
        clock=time.monotonic,
    ):
        """max_envs: the most environments remembered at once (None: no limit); idle_timeout:
        seconds after which an environment that sent nothing is forgotten by `forget_idle`
        (None: never); clock: the time those seconds are counted in."""
        self.sup = supervisor
        self.skip_events = skip_events  # event kinds nobody wants (e.g. "update")
        self.max_envs = max_envs if max_envs is not None else math.inf
        self.idle_timeout = idle_timeout
        self.clock = clock
        self.slots: dict[str, int] = {}  # environment (as text) -> engine row
        self._keys: list[str | None] = []  # engine row -> environment (None: forgotten)
        self.groups: dict[str, set] = {}  # batch group -> its environments, as text
        self._group_seen: dict[str, float] = {}  # batch group -> when it last sent
        # batch group -> its last env list in which every row was valid and distinct, and
        # their engine rows
        self._group_rows: dict[str, tuple[list, np.ndarray]] = {}
        # per engine row: the last accepted seq and episode, when it last sent (inf: a
        # forgotten row, waiting for the next compaction), and whether a sample of it reached
        # the checks (what it sends after that is no first contact)
        self._tables = {"_last": _NO_SEQ, "_episode": 0, "_seen": np.inf, "_heard": False}
        self._last = np.full(16, _NO_SEQ, dtype=np.int64)
        self._episode = np.zeros(16, dtype=np.int64)
        self._seen = np.full(16, np.inf)
        self._heard = np.zeros(16, dtype=bool)
        self._dead = 0  # forgotten rows not compacted away yet
        # the fields the model reads but does not declare: their shapes are each
        # environment's own, fixed by its first sample that sends one (engine row -> name ->
        # shape), so that no environment's shapes bind another's (docs/architecture.md)
        declared = supervisor.model.fields or {}
        self._free = tuple(sorted(n for n in supervisor.fields_read if n not in declared))
        self._fixed: dict[int, dict[str, tuple]] = {}
        if self._free:
            supervisor.fixes_shapes = False
        self._now = clock()
        self.counters: Counter = Counter()

    # --------------------------------------------------------------------------- environments
    def environments(self) -> int:
        """How many environments have had a sample accepted."""
        return int(np.count_nonzero(self._last != _NO_SEQ))

    def slot(self, env) -> int:
        """The engine row of an environment, or -1 for a new one past `max_envs`. Its
        identity is its text, as in its key expression: `0` and `"0"` are the same
        environment `cep/0`."""
        key = str(env)
        slot = self.slots.get(key)
        if slot is None:
            if len(self.slots) >= self.max_envs:
                return -1
            slot = self.slots[key] = len(self._keys)
            self._keys.append(key)
            self._resize(slot + 1, grow=True)
            self._seen[slot] = self._now  # known from now: forgotten if idle
        return slot

    def _resize(self, top: int, grow: bool = False, keep=None) -> None:
        """The per-row tables: grown to hold rows 0..top-1, or (`keep`) made anew of the
        rows kept."""
        if grow and top <= len(self._last):
            return
        size = max(top, 2 * len(self._last)) if grow else max(16, top)
        for name, fill in self._tables.items():
            old = getattr(self, name)
            new = np.full(size, fill, dtype=old.dtype)
            if keep is None:
                new[: len(old)] = old
            else:
                new[: len(keep)] = old[keep]
            setattr(self, name, new)

    def state_bytes(self) -> int:
        """The memory of the environments' state: the engine's columns and these tables."""
        tables = self._last.nbytes + self._episode.nbytes + self._seen.nbytes
        return self.sup.state_bytes() + tables

    def forget_idle(self, now: float | None = None) -> int:
        """Forget the environments (and batch groups) that sent nothing for `idle_timeout`
        seconds: their engine rows, intervals, `seq` and episode. The next sample of one starts
        it afresh, as if it were new. Compacts the engine's rows once more of them are free
        than live. Returns how many environments were forgotten."""
        if self.idle_timeout is None:
            return 0
        now = self.clock() if now is None else now
        cutoff = now - self.idle_timeout
        for group in [g for g, at in self._group_seen.items() if at < cutoff]:
            del self._group_seen[group]
            self.groups.pop(group, None)
            self._group_rows.pop(group, None)
        idle = np.flatnonzero(self._seen[: len(self._keys)] < cutoff)
        if not len(idle):
            return 0
        for row in idle.tolist():
            del self.slots[self._keys[row]]
            self._keys[row] = None
            self._fixed.pop(row, None)
        self._last[idle] = _NO_SEQ
        self._seen[idle] = np.inf
        self._heard[idle] = False
        self._dead += len(idle)
        self._group_rows.clear()  # (their cached rows may name forgotten ones)
        self.counters["forgotten"] += len(idle)
        if self._dead > len(self.slots) and len(self._keys) > 64:
            self.compact()
        return len(idle)

    def compact(self) -> None:
        """Renumber the live environments' engine rows 0..n-1 and let the engine drop the
        rest (`Supervisor.compact`): the memory of forgotten environments goes back."""
        keep = np.array([row for row, key in enumerate(self._keys) if key is not None],
                        dtype=np.int64)  # fmt: skip
        self.sup.compact(keep, capacity=max(16, len(keep)))
        self._keys = [self._keys[row] for row in keep.tolist()]
        self.slots = {key: row for row, key in enumerate(self._keys)}  # a new dict: it shrinks
        self._resize(len(keep), keep=keep)
        fixed = self._fixed
        self._fixed = {new: fixed[old] for new, old in enumerate(keep.tolist()) if old in fixed}
        self._dead = 0
        self._group_rows.clear()
        log.info("compacted the state to %d environments", len(keep))

    def snapshot(self) -> SessionState:
        """A copy of what the session holds of its live environments (changing nothing): what
        `restore` starts another session from, which then answers as this one would."""
        live = [row for row, key in enumerate(self._keys) if key is not None]
        rows = np.array(live, dtype=np.int64)
        fixed = self._fixed
        return SessionState(
            envs=[self._keys[row] for row in live],
            last=self._last[rows].copy(),
            episode=self._episode[rows].copy(),
            fixed={k: dict(fixed[row]) for k, row in enumerate(live) if row in fixed},
            groups={group: sorted(members) for group, members in self.groups.items()},
            columns=self.sup.snapshot(rows),
        )

    def restore(self, state: SessionState) -> None:
        """Hold what `state` holds instead of anything held: its environments (each heard
        from now), their seqs and episodes, shapes, groups and engine state. ValueError,
        before anything changes, where its engine state does not fit the model's."""
        n = len(state.envs)
        if not (len(state.last) == len(state.episode) == n and len(set(state.envs)) == n):
            raise ValueError("the environments, their seqs and episodes do not match")
        names = {name for shapes in state.fixed.values() for name in shapes}
        if not names <= set(self._free):
            raise ValueError(f"shapes of fields the model reads undeclared: none of "
                             f"{sorted(names - set(self._free))}")  # fmt: skip
        self.sup.restore(state.columns, capacity=max(16, n))
        self._keys = list(state.envs)
        self.slots = {key: row for row, key in enumerate(self._keys)}
        for name, fill in self._tables.items():
            setattr(self, name, np.full(max(16, n), fill, dtype=getattr(self, name).dtype))
        self._last[:n], self._episode[:n] = state.last, state.episode
        self._now = self.clock()
        self._seen[:n], self._heard[:n] = self._now, True
        self._fixed = {row: dict(shapes) for row, shapes in state.fixed.items()}
        self.groups = {group: set(members) for group, members in state.groups.items()}
        self._group_seen = dict.fromkeys(self.groups, self._now)
        self._group_rows, self._dead = {}, 0

    # --------------------------------------------------------------------------- admission
    def admit(self, columns: Columns) -> Answer:
        """Check, evaluate and commit the rows of `columns` in their order (a batch's as one
        burst); what each got is in the `Answer`."""
        n = len(columns)
        answer = Answer(columns, self.counters, self.skip_events)
        self.counters["samples_in"] += n
        self._now = self.clock()
        for err in columns.errors.values():
            self.counters[f"rejected:{err.code}"] += 1
        slots = None
        if columns.group is not None:
            self._group_seen[columns.group] = self._now
            slots = self._batch_members(columns, answer)
        if answer.errors.count(None) == n:
            keep = range(n)
        else:
            keep = [i for i in range(n) if answer.errors[i] is None]
        if not keep:
            return answer
        if columns.group is not None or len(set(columns.key[i] for i in keep)) == len(keep):
            bursts = [keep]
        else:  # an environment's next sample: the next tick
            bursts, seen = [[]], set()
            for i in keep:
                if columns.key[i] in seen:
                    bursts.append([])
                    seen = set()
                bursts[-1].append(i)
                seen.add(columns.key[i])
        for rows in bursts:  # (all of them: range(n), made at C speed)
            rows = np.arange(n) if type(rows) is range else np.asarray(rows, dtype=np.intp)
            self._answer(columns, rows, None if slots is None else slots[rows], answer)
        return answer

    def _batch_members(self, columns: Columns, answer: Answer):
        """Reject the rows of environments outside the batch's group (unknown_env) and the
        repeats of an environment within the batch. A group's environments are the
        well-typed ids of its first batch; a group sends the same ones batch after batch, so
        its env list is compared with the last one (one C-level list comparison) first, and
        their engine rows are returned (else None: looked up as the rows are checked)."""
        group, env = columns.group, columns.env
        known = self._group_rows.get(group)
        if known is not None and known[0] == env and not columns.errors:
            return known[1]
        members = self.groups.get(group)
        if members is None:
            members = self.groups[group] = {str(e) for e in env if type(e) in (int, str)}
        seen: set[str] = set()
        for i, e in enumerate(env):
            if answer.errors[i] is not None:
                continue
            key = str(e)  # identity: its text (see `slot`)
            if key not in members:
                answer.reject(i, P.ProtocolError(
                    P.UNKNOWN_ENV,
                    f"env {P.shown(e)} is not in batch group {P.shown(group)} (its "
                    "environments are those of its first batch)", int(columns.seq[i]), e,
                ))  # fmt: skip
            elif key in seen:
                answer.reject(i, P.ProtocolError(
                    P.BAD_SHAPE, f"env {P.shown(e)} appears twice in the batch",
                    int(columns.seq[i]), e,
                ))  # fmt: skip
            seen.add(key)
        if all(err is None for err in answer.errors):
            slots = np.array([self.slot(e) for e in env], dtype=np.int64)
            if (slots >= 0).all():  # (a refused environment is refused at admission)
                self._group_rows[group] = (list(env), slots)
            return slots
        return None

    def _answer(self, columns: Columns, rows: np.ndarray, slots, answer: Answer) -> None:
        """Check, evaluate and commit a burst of distinct environments (`rows` of `columns`).

        The check (environments, seq, shapes, the action) changes nothing; the tick of the
        accepted rows follows, and only a tick that succeeded commits their seqs, counters and
        answers. A check or a tick that fails is tried again on each half of the burst: a
        lone sample whose tick still fails gets an evaluation_error (its seq taken, as a state
        checked alone has it), one whose check fails an internal_error."""
        try:
            slots, accepted, gaps, last = self._check(columns, rows, slots, answer)
        except Exception as exc:  # noqa: BLE001 - whose it is, each half finds
            if len(rows) > 1:
                return self._halves(columns, rows, slots, answer)
            i = int(rows[0])
            answer.reject(i, P.internal_error(exc, int(columns.seq[i]), columns.env[i]))
            return None
        if not len(accepted):
            return None
        if self._free and len(accepted) > 1:  # environments whose shapes differ: a tick each
            groups = self._shape_groups(columns, rows[accepted], slots[accepted])
            if len(groups) > 1:
                for part in groups:
                    self._answer(columns, rows[accepted][part], slots[accepted][part], answer)
                return None
        single = len(accepted) == 1
        if single:  # a lone sample's seq is taken whether its tick succeeds or not
            self._commit(columns, rows, slots, accepted, gaps, last, answer)
        try:
            fb = self._tick(columns, rows[accepted], slots[accepted])
        except Exception as exc:  # noqa: BLE001 - one sample's data, not the daemon's end
            if not single:  # nothing committed: each half on its own finds whose it was
                return self._halves(columns, rows[accepted], slots[accepted], answer)
            i = int(rows[accepted[0]])
            answer.reject(i, P.ProtocolError(
                P.EVALUATION, _evaluation_problem(exc), int(columns.seq[i]), columns.env[i]
            ))  # fmt: skip
            return None
        if not single:
            self._commit(columns, rows, slots, accepted, gaps, last, answer)
        if self._free:
            self._fix_shapes(columns, rows[accepted], slots[accepted])
        picked = rows if len(accepted) == len(rows) else rows[accepted]
        if answer.fresh is not None:
            self._restarted(columns, picked, answer)
        every = len(picked) == len(columns)  # (rows are in order: all of them)
        env = columns.env if every else [columns.env[i] for i in picked.tolist()]
        self.counters["feedback_out"] += len(picked)
        answer.parts.append((fb, picked.tolist(), env, columns.seq[picked]))
        return None

    def _restarted(self, columns: Columns, picked: np.ndarray, answer: Answer) -> None:
        """Mark the answered rows that are their environment's first contact with this
        session (new since it started, or forgotten since: it holds no state of it) and whose
        sample is no episode's start (step 0, or `reset`): the episode began before what this
        session saw, its intervals with it (docs/protocol.md, "Order, seq and episodes")."""
        lost = answer.fresh[picked] & (columns.step[picked] != 0) & ~columns.reset[picked]
        if lost.any():
            answer.restarted += picked[lost].tolist()
            self.counters["restarted"] += int(np.count_nonzero(lost))

    def _halves(self, columns, rows, slots, answer) -> None:
        half = len(rows) // 2
        for part in (slice(None, half), slice(half, None)):
            self._answer(columns, rows[part], None if slots is None else slots[part], answer)

    def _check(self, columns: Columns, rows: np.ndarray, slots, answer: Answer):
        """The burst's engine rows, its accepted rows (positions in `rows`), those of them
        with a seq gap, and the last accepted seq of each row; the rejected ones are
        answered. Nothing is changed but when each environment was last heard from (a
        rejected sample counts too). An environment that starts a new episode with `reset`
        starts its seq afresh (docs/protocol.md)."""
        if slots is None:
            slots = np.array([self.slot(columns.key[i]) for i in rows.tolist()], dtype=np.int64)
        seq, reset = columns.seq[rows], columns.reset[rows]
        self._resize(int(slots.max(initial=0)) + 1, grow=True)
        refused = slots < 0  # (new environments past max_envs: no row of their own)
        held = np.maximum(slots, 0)  # (a refused one reads row 0, and is masked)
        last = np.where(refused, _NO_SEQ, self._last[held])
        self._seen[slots[~refused]] = self._now  # it sent something, accepted or not
        heard = self._heard[held] | refused
        if not heard.all():  # first contacts (once: a half checked again is none)
            if answer.fresh is None:
                answer.fresh = np.zeros(len(columns), dtype=bool)
            answer.fresh[rows[~heard]] = True
            self._heard[slots[~heard]] = True
        known = last != _NO_SEQ
        if reset.any():  # a restarting agent: reset and another episode than the last
            episode = columns.episode[rows]
            known &= ~(reset & (episode != self._episode[held]))
        repeat = known & (seq <= last)
        reasons = self._shape_problems(columns, rows, slots)
        for j in np.flatnonzero(repeat | refused).tolist() + list(reasons):
            i = int(rows[j])
            if answer.errors[i] is not None:
                continue
            if refused[j]:
                answer.reject(i, P.ProtocolError(
                    P.TOO_MANY_ENVS,
                    f"env {P.shown(columns.env[i])} is new and the supervisor already serves "
                    f"its limit of {self.max_envs} environments", int(seq[j]), columns.env[i],
                ))  # fmt: skip
            elif repeat[j]:  # a repeat before a bad shape, as the checks go one by one
                answer.reject(i, _seq_problem(int(seq[j]), int(last[j]), columns.env[i]))
            else:
                answer.reject(i, P.ProtocolError(P.BAD_SHAPE, reasons[j], int(seq[j]),
                                                 columns.env[i]))  # fmt: skip
        if answer.errors.count(None) == len(answer.errors):
            accepted = np.arange(len(rows))
        else:
            ok = np.array([answer.errors[i] is None for i in rows.tolist()], dtype=bool)
            accepted = np.flatnonzero(ok)
        gaps = accepted[(known & (seq > last + 1))[accepted]]
        return slots, accepted, gaps, last

    def _commit(self, columns, rows, slots, accepted, gaps, last, answer: Answer) -> None:
        """Take the accepted rows' seqs and episodes; their gaps are reported."""
        picked = rows[accepted]
        self._last[slots[accepted]] = columns.seq[picked]
        self._episode[slots[accepted]] = columns.episode[picked]
        for j in gaps.tolist():
            i = int(rows[j])
            gap = _seq_problem(int(columns.seq[i]), int(last[j]), columns.env[i])
            answer.warnings.setdefault(i, []).append(gap)
            self.counters["gaps"] += 1

    def _sent_shapes(self, columns: Columns, name: str, rows: np.ndarray) -> list:
        """The shape of field `name` in each of the rows (None: not sent, or nil)."""
        values = columns.fields[name]
        if isinstance(values, np.ndarray):
            given = columns.given.get(name)
            sent = np.ones(len(rows), dtype=bool) if given is None else given[rows]
            if values.ndim == 1:
                sent &= ~np.isnan(values[rows])
            got = values.shape[1:]
            return [got if s else None for s in sent.tolist()]
        picked = (values[i] for i in rows.tolist())
        return [None if v is None or (v.shape == () and v != v) else v.shape for v in picked]

    def _env_shapes(self, columns: Columns, rows: np.ndarray, slots: np.ndarray):
        """Per field the model reads but does not declare (and the rows send): each row's
        shape of it, what it sends or else what its environment fixed (None: either)."""
        fixed = self._fixed
        out = {}
        for name in self._free:
            if name in columns.fields:
                sent = self._sent_shapes(columns, name, rows)
                out[name] = [got if got is not None else fixed.get(slot, {}).get(name)
                             for got, slot in zip(sent, slots.tolist(), strict=True)]  # fmt: skip
        return out

    def _shape_groups(self, columns: Columns, rows, slots) -> list[np.ndarray]:
        """The positions of the rows whose fields the model reads but does not declare
        have the same shapes: one tick each."""
        shapes = self._env_shapes(columns, rows, slots)
        groups: dict[tuple, list] = {}
        for j, key in enumerate(zip(*shapes.values(), strict=True)) if shapes else ():
            groups.setdefault(key, []).append(j)
        return [np.asarray(g, dtype=np.intp) for g in groups.values()] or [np.arange(len(rows))]

    def _fix_shapes(self, columns: Columns, rows: np.ndarray, slots: np.ndarray) -> None:
        """The shapes the evaluated rows sent, fixed for their environments where new."""
        fixed = self._fixed
        for name in self._free:
            if name in columns.fields:
                sent = self._sent_shapes(columns, name, rows)
                for got, slot in zip(sent, slots.tolist(), strict=True):
                    if got is not None:
                        fixed.setdefault(slot, {}).setdefault(name, got)

    def _shape_problems(self, columns: Columns, rows: np.ndarray, slots) -> dict[int, str]:
        """Why the burst's rows (positions in `rows`) whose fields or action do not fit the
        model's shapes are bad_shape (a field's reason before the action's). A field's shape
        is the model's (declared), or the one its environment's first sample of it fixed;
        nil fits any; a field the model does not read is not looked at."""
        reasons: dict[int, str] = {}
        read, fixed_of = self.sup.fields_read, self._fixed
        for name, values in columns.fields.items():
            if name not in read:
                continue
            fixed = self.sup.field_shape(name)
            if fixed is None:
                if name in self._free:
                    sent = self._sent_shapes(columns, name, rows)
                    for j, (got, slot) in enumerate(zip(sent, slots.tolist(), strict=True)):
                        own = fixed_of.get(slot, {}).get(name)
                        if got is not None and own is not None and got != own:
                            reasons.setdefault(j, f"field {name!r}: expected shape "
                                                  f"{list(own)}, got {list(got)}")  # fmt: skip
                continue
            if isinstance(values, np.ndarray):
                got = values.shape[1:]
                if got == fixed:
                    continue
                given = columns.given.get(name)
                sent = np.ones(len(rows), dtype=bool) if given is None else given[rows]
                if got == ():
                    sent &= ~np.isnan(values[rows])
                wrong = [(j, got) for j in np.flatnonzero(sent).tolist()]
            else:
                wrong = [(j, v.shape) for j, v in enumerate(values[i] for i in rows.tolist())
                         if v is not None and v.shape != fixed]  # fmt: skip
            for j, got in wrong:
                reasons.setdefault(j, f"field {name!r}: expected shape {list(fixed)}, got "
                                      f"{list(got)}")  # fmt: skip
        sizes = columns.action_size[rows]
        n = self.sup.n_actions
        for j in np.flatnonzero((sizes >= 0) & (sizes != n)).tolist():
            reasons.setdefault(j, f"field 'action' has {int(sizes[j])} components, the model "
                                  f"{n} ({', '.join(self.sup.model.action_names)})")  # fmt: skip
        return reasons

    def _tick(self, columns: Columns, rows: np.ndarray, slots: np.ndarray):
        """One engine tick over the rows (their fields: missing where not sent)."""
        every = len(rows) == len(columns) and (len(rows) < 2 or rows[-1] == len(rows) - 1)
        fields = {}
        sup = self.sup
        read, takes_all = sup.fields_read, sup.takes_all_fields
        own = self._env_shapes(columns, rows, slots) if self._free else {}
        for name, values in columns.fields.items():
            if name not in read and not takes_all:
                continue  # a field the model does not read
            fixed = sup.field_shape(name)
            if fixed is None and name in own:  # the environments' own (one, in a tick)
                fixed = next((s for s in own[name] if s is not None), None)
            if isinstance(values, np.ndarray):
                value = values if every else values[rows]
                if fixed is not None and value.shape[1:] != fixed:  # (every row's is nil)
                    value = np.full((len(rows), *fixed), np.nan)
            else:
                value, _ = stacked([values[i] for i in rows.tolist()])
                if not isinstance(value, np.ndarray):  # not fixed yet: the first tick fixes it
                    shapes = sorted({v.shape for v in value if v is not None})
                    raise ValueError(f"field {name!r} comes in shapes {shapes}")
                if fixed is not None and value.shape[1:] != fixed:
                    value = np.full((len(rows), *fixed), np.nan)
            fields[name] = value
        pick = slice(None) if every else rows
        return self.sup.step(
            fields, step=columns.step[pick], episode=columns.episode[pick], t=columns.t[pick],
            reset=columns.reset[pick], env=slots,
        )  # fmt: skip
