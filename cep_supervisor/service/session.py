"""From states to answers: the part the daemon and replay share (docs/protocol.md, "Ordering").

A `Session` owns one `Supervisor`, maps the senders' environment ids to engine rows, checks
`seq` order per environment, and admits `intake.Columns` (whatever form the states came in)
through one path, `admit`: rows of distinct environments form a burst, the columns of one
engine tick, so that independent environments share one vectorised tick while each
environment's samples keep their order. A burst is checked in one pass (seq repeats and gaps,
field shapes, the action), evaluated in one tick, and only then committed. The answers are
those of checking and evaluating the states one at a time, in their order: a tick that fails
is tried again on each half of its burst, down to the one sample that fails, which gets its
own error, so that nothing an input holds can cost another its answer. What a call made is
an `Answer` (answer.py); the shapes of the fields a model reads undeclared are each
environment's own (own_shapes.py).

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

import numpy as np

from ..engine import EvaluationError, Supervisor
from . import protocol as P
from .answer import Answer
from .intake import Columns, stacked
from .own_shapes import OwnShapes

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
        # the fields the model reads undeclared: each environment's own shapes (own_shapes.py)
        declared = supervisor.model.fields or {}
        self.shapes = OwnShapes(tuple(sorted(n for n in supervisor.fields_read
                                             if n not in declared)))  # fmt: skip
        if self.shapes.names:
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
            self.shapes.fixed.pop(row, None)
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
        self.shapes.renumbered(keep.tolist())
        self._dead = 0
        self._group_rows.clear()
        log.info("compacted the state to %d environments", len(keep))

    def snapshot(self) -> SessionState:
        """A copy of what the session holds of its live environments (changing nothing): what
        `restore` starts another session from, which then answers as this one would."""
        live = [row for row, key in enumerate(self._keys) if key is not None]
        rows = np.array(live, dtype=np.int64)
        return SessionState(
            envs=[self._keys[row] for row in live],
            last=self._last[rows].copy(),
            episode=self._episode[rows].copy(),
            fixed=self.shapes.snapshot(live),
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
        if not names <= set(self.shapes.names):
            raise ValueError(f"shapes of fields the model reads undeclared: none of "
                             f"{sorted(names - set(self.shapes.names))}")  # fmt: skip
        self.sup.restore(state.columns, capacity=max(16, n))
        self._keys = list(state.envs)
        self.slots = {key: row for row, key in enumerate(self._keys)}
        for name, fill in self._tables.items():
            setattr(self, name, np.full(max(16, n), fill, dtype=getattr(self, name).dtype))
        self._last[:n], self._episode[:n] = state.last, state.episode
        self._now = self.clock()
        self._seen[:n], self._heard[:n] = self._now, True
        self.shapes.fixed = {row: dict(shapes) for row, shapes in state.fixed.items()}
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
        if self.shapes.names and len(accepted) > 1:  # environments whose shapes differ: a tick each
            groups = self.shapes.groups(columns, rows[accepted], slots[accepted])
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
        if self.shapes.names:
            self.shapes.fix(columns, rows[accepted], slots[accepted])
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

    def _shape_problems(self, columns: Columns, rows: np.ndarray, slots) -> dict[int, str]:
        """Why the burst's rows (positions in `rows`) whose fields or action do not fit the
        model's shapes are bad_shape (a field's reason before the action's). A field's shape
        is the model's (declared), or the one its environment's first sample of it fixed;
        nil fits any; a field the model does not read is not looked at."""
        reasons: dict[int, str] = {}
        read, shapes = self.sup.fields_read, self.shapes
        for name, values in columns.fields.items():
            if name not in read:
                continue
            fixed = self.sup.field_shape(name)
            if fixed is None:
                if name in shapes.names:
                    shapes.problems(columns, name, rows, slots, reasons)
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
        own = self.shapes.of_rows(columns, rows, slots) if self.shapes.names else {}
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
