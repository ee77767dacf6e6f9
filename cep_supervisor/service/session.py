"""From a stream of state messages to feedback messages: the part the daemon and replay share.

A `Session` owns one `Supervisor`, maps the senders' environment ids to engine rows, checks
`seq` order per environment, and evaluates states in bursts: states of distinct environments
as the columns of one engine tick, so that independent environments share one vectorised tick
while each environment's samples keep their order (docs/protocol.md, "Ordering").

Every input goes through one admission path (`_answer`): whether it came alone (lock-step),
streamed, or as a row of a batch, a burst is checked in one pass (seq repeats and gaps, field
shapes and the action), evaluated in one tick, and only then committed. The answers are those
of checking and evaluating the states one at a time, in their order: a tick that fails is
tried again on each half of its burst, down to the one sample that fails, which gets its own
error, so that a bad sample never costs another environment its feedback. Whatever fails
inside (a check, a tick, the answer's messages) is that one sample's problem: nothing an
input holds can cost the others of its burst their answers.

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
from dataclasses import dataclass, field

import numpy as np

from ..engine import EvaluationError, Supervisor
from . import protocol as P

log = logging.getLogger("cep_supervisor.session")

_NO_SEQ = np.iinfo(np.int64).min  # no sample accepted yet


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


_logged_kinds: set[type] = set()  # the unexpected exceptions already logged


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


def internal_error(exc: Exception, seq=None, env=None) -> P.ProtocolError:
    """The error of one input on which the supervisor failed unforeseen (a bug, logged with
    its traceback once per kind): the input is rejected, and every other one answered."""
    if type(exc) not in _logged_kinds:
        _logged_kinds.add(type(exc))
        log.error("an input made the supervisor fail: %s", type(exc).__name__, exc_info=exc)
    return P.ProtocolError(
        P.INTERNAL, f"the supervisor failed on this input: {type(exc).__name__}", seq, env
    )


def _missing(value: np.ndarray) -> bool:
    """nil (a NaN number): missing data, which fits a field of any shape."""
    return value.shape == () and bool(np.isnan(value))


def _parsed(key_env: str, msg, limits: P.Limits) -> P.StateSample | P.ProtocolError:
    """The full check of one decoded state: its sample, or why it is rejected."""
    try:
        return P.parse_keyed_state(msg, key_env, limits)
    except P.ProtocolError as err:
        err.env = key_env if err.env is None else err.env
        err.__traceback__ = None  # kept in a Result: not the frames (and the payload) with it
        return err
    except Exception as exc:  # noqa: BLE001 - whatever it holds, it is this state's problem
        return internal_error(exc, env=key_env)


def _envelope(msg, key_env: str, limits: P.Limits):
    """`P.plain_envelope`, or None (the full check then says why) where it fails."""
    try:
        return P.plain_envelope(msg, key_env, limits)
    except Exception:  # noqa: BLE001
        return None


@dataclass
class Result:
    """What one input produced: a feedback (with its events) or an error."""

    sample: P.StateSample | None
    feedback: dict | None = None
    events: list = field(default_factory=list)
    error: P.ProtocolError | None = None
    warnings: list = field(default_factory=list)  # e.g. a seq gap; the sample is still accepted


class _Burst:
    """States of distinct environments as the columns of one engine tick, with where each
    came from (`origin`: its index in the caller's list of results).

    The fields are columns already (`fields`, for states in the plain form and batches: every
    row has the same shapes), or per sample (`samples`, fully checked states: stacked when the
    burst is evaluated). `actions` holds each row's action (or None) for the shape check;
    `whole` is a batch's action array, checked once."""

    __slots__ = ("kind", "env", "episode", "step", "seq", "t", "reset", "fields", "samples",
                 "actions", "whole", "origin", "make_sample", "slots")  # fmt: skip

    def __init__(self, kind, env, episode, step, seq, t, reset, origin, *, fields=None,
                 samples=None, actions=None, whole=None, make_sample=None, slots=None):  # fmt: skip
        self.kind = kind  # "samples", "plain" (states in the plain form) or "batch"
        self.env = env  # ids as sent
        self.episode = np.asarray(episode, dtype=np.int64)
        self.step = np.asarray(step, dtype=np.float64)
        self.seq = np.asarray(seq, dtype=np.int64)
        self.t = np.asarray(t, dtype=np.float64)  # NaN where the sender gave none
        self.reset = np.asarray(reset, dtype=bool)
        self.origin = origin
        self.fields = fields
        self.samples = samples
        self.actions = actions
        self.whole = whole
        self.make_sample = make_sample  # row -> its StateSample, for columns (on demand)
        self.slots = slots  # each row's engine row, where known already

    @classmethod
    def of_samples(cls, samples: list[P.StateSample], origin: list[int]) -> _Burst:
        return cls(
            "samples",
            [s.env for s in samples],
            [s.episode for s in samples],
            [s.step for s in samples],
            [s.seq for s in samples],
            [np.nan if s.t is None else s.t for s in samples],
            [s.reset for s in samples],
            origin,
            samples=samples,
            actions=[s.action for s in samples],
        )

    def __len__(self) -> int:
        return len(self.env)

    def rows(self, pick: np.ndarray) -> _Burst:
        """The burst of some of its rows (their order kept)."""
        idx = pick.tolist()
        return _Burst(
            self.kind,
            [self.env[i] for i in idx],
            self.episode[pick],
            self.step[pick],
            self.seq[pick],
            self.t[pick],
            self.reset[pick],
            [self.origin[i] for i in idx],
            fields=None if self.fields is None else {k: v[pick] for k, v in self.fields.items()},
            samples=None if self.samples is None else [self.samples[i] for i in idx],
            actions=None if self.actions is None else [self.actions[i] for i in idx],
            whole=None if self.whole is None else self.whole[pick],
            make_sample=None if self.make_sample is None else (
                lambda j, f=self.make_sample: f(idx[j])
            ),
            slots=None if self.slots is None else self.slots[pick],
        )  # fmt: skip

    def sample(self, j: int) -> P.StateSample | None:
        if self.samples is not None:
            return self.samples[j]
        return None if self.make_sample is None else self.make_sample(j)


class _Part:
    """One successful tick over some of a burst's rows: its Feedback and those rows."""

    __slots__ = ("fb", "rows", "env", "seq")

    def __init__(self, fb, rows: list[int], env: list, seq: np.ndarray):
        self.fb, self.rows, self.env, self.seq = fb, rows, env, seq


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
        # per engine row: the last accepted seq and episode, and when it last sent (inf: a
        # forgotten row, waiting for the next compaction)
        self._last = np.full(16, _NO_SEQ, dtype=np.int64)
        self._episode = np.zeros(16, dtype=np.int64)
        self._seen = np.full(16, np.inf)
        self._dead = 0  # forgotten rows not compacted away yet
        self._now = clock()
        self._last_layout: P.FieldLayout | None = None  # of the last plain states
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
            self._rows(slot + 1)[slot] = self._now  # known from now: forgotten if idle
        return slot

    def _rows(self, top: int) -> np.ndarray:
        """Room for engine rows 0..top-1 in the per-row tables; the `_seen` table."""
        if top > len(self._last):
            size = max(top, 2 * len(self._last))
            for name, fill in (("_last", _NO_SEQ), ("_episode", 0), ("_seen", np.inf)):
                old = getattr(self, name)
                grown = np.full(size, fill, dtype=old.dtype)
                grown[: len(old)] = old
                setattr(self, name, grown)
        return self._seen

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
        self._last[idle] = _NO_SEQ
        self._seen[idle] = np.inf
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
        size = max(16, len(keep))
        for name, fill in (("_last", _NO_SEQ), ("_episode", 0), ("_seen", np.inf)):
            old = getattr(self, name)
            new = np.full(size, fill, dtype=old.dtype)
            new[: len(keep)] = old[keep]
            setattr(self, name, new)
        self._dead = 0
        self._group_rows.clear()
        log.info("compacted the state to %d environments", len(keep))

    # --------------------------------------------------------------------------- the inputs
    def process(self, samples: list[P.StateSample]) -> list[Result]:
        """Evaluate checked samples in their order; one Result per sample, in that order."""
        self.counters["samples_in"] += len(samples)
        self._now = self.clock()
        results = [Result(s) for s in samples]
        burst: list[int] = []
        envs: set[str] = set()
        for i, s in enumerate(samples):
            env = str(s.env)  # its identity (see `slot`)
            if env in envs:  # the environment's next sample: the next tick
                self._answer_samples(samples, burst, results)
                burst, envs = [], set()
            burst.append(i)
            envs.add(env)
        self._answer_samples(samples, burst, results)
        return results

    def _answer_samples(self, samples, idx: list[int], results: list[Result]) -> None:
        if idx:
            self._answer(_Burst.of_samples([samples[i] for i in idx], idx), results)

    def process_states(
        self, states: list[tuple[str, object]], limits: P.Limits | None = None,
        keep_samples: bool = False,
    ) -> list[Result]:  # fmt: skip
        """Check and evaluate decoded state maps, each with the env of the key it came on, in
        their order: one Result per state, the same as `parse_keyed_state` on each and then
        `process`. Consecutive states in the plain form (`P.plain_envelope`, one
        `P.FieldLayout`) of distinct environments are checked and evaluated as columns,
        without decoding each array or making a StateSample (`keep_samples` makes their samples
        anyway, e.g. for a timeline); every other state, and a lone state, takes the full
        check."""
        limits = limits or P.Limits()
        self.counters["samples_in"] += len(states)
        self._now = self.clock()
        results: list[Result] = [Result(None) for _ in states]
        if len(states) == 1:  # a lone state (a lock-step query): columns of one cost more
            states_iter = [(0, None, states[0])]
        else:
            try:
                states_iter = [
                    (i, P.plain_envelope(msg, key_env, limits), (key_env, msg))
                    for i, (key_env, msg) in enumerate(states)
                ]
            except Exception:  # noqa: BLE001 - one of them: each on its own
                states_iter = [
                    (i, _envelope(msg, key_env, limits), (key_env, msg))
                    for i, (key_env, msg) in enumerate(states)
                ]
        plain: list[tuple[int, tuple, dict]] = []  # a run of plain states of one layout
        parsed: list[tuple[int, P.StateSample]] = []  # a run of fully checked states
        envs: set[str] = set()  # the environments of the run
        layout = None
        for i, envelope, (key_env, msg) in states_iter:
            if envelope is not None:
                try:
                    fits = bool(plain) and key_env not in envs and layout.fits(msg)
                    new_layout = None if fits else self._layout(msg, limits)
                except Exception:  # noqa: BLE001 - the full check below says what it is
                    fits, new_layout = False, None
                if fits:
                    plain.append((i, envelope, msg))  # the run goes on
                    envs.add(key_env)
                    continue
                if new_layout is not None:  # a new run of plain states
                    ran = bool(plain or parsed)
                    self._flush(plain, parsed, layout, results, keep_samples, limits)
                    plain, parsed, envs = [], [], set()
                    # checked again against the shapes that run's tick may have fixed
                    layout = new_layout if not ran or self._fits_engine(new_layout) else None
                    if layout is not None:
                        plain.append((i, envelope, msg))
                        envs.add(key_env)
                        continue
            checked = _parsed(key_env, msg, limits)
            if isinstance(checked, P.ProtocolError):
                results[i].error = checked
                self.counters[f"rejected:{checked.code}"] += 1
                continue
            results[i].sample = checked
            if plain or str(checked.env) in envs:
                self._flush(plain, parsed, layout, results, keep_samples, limits)
                plain, parsed, envs = [], [], set()
            parsed.append((i, checked))
            envs.add(str(checked.env))
        self._flush(plain, parsed, layout, results, keep_samples, limits)
        return results

    def _flush(self, plain, parsed, layout, results, keep_samples, limits) -> None:
        """Answer a run of plain states, or of fully checked ones."""
        if parsed:
            idx = [i for i, _ in parsed]
            self._answer(_Burst.of_samples([s for _, s in parsed], idx), results)
        if not plain:
            return
        try:
            burst = self._plain_burst(plain, layout, results, keep_samples)
        except Exception:  # noqa: BLE001 - as columns they fail: each takes the full check
            self._flush_one_by_one(plain, results, limits)
            return
        self._answer(burst, results)

    def _plain_burst(self, plain, layout, results, keep_samples) -> _Burst:
        """A run of plain states as the columns of one burst."""
        msgs = [m for _, _, m in plain]
        env_ids, episode, step, seq, t, reset = map(
            list, zip(*(e for _, e, _ in plain), strict=True)
        )
        fields = layout.columns(msgs)
        actions = [m.get("action") for m in msgs]

        def make_sample(j: int) -> P.StateSample:
            action = actions[j]
            return P.StateSample(
                env_ids[j], episode[j], step[j], seq[j], t[j],
                {name: col[j] for name, col in fields.items()},
                None if action is None else np.array(action, dtype=np.float64), reset[j],
            )  # fmt: skip

        burst = _Burst(
            "plain", env_ids, episode, step, seq, [np.nan if x is None else x for x in t], reset,
            [i for i, _, _ in plain], fields=fields, actions=actions, make_sample=make_sample,
        )  # fmt: skip
        if keep_samples:
            for j, i in enumerate(burst.origin):
                results[i].sample = make_sample(j)
        return burst

    def _flush_one_by_one(self, plain, results, limits) -> None:
        """Plain states whose columns could not be made, each checked in full: they are of
        distinct environments, so they still form one burst."""
        good: list[tuple[int, P.StateSample]] = []
        for i, envelope, msg in plain:
            checked = _parsed(str(envelope[0]), msg, limits)
            if isinstance(checked, P.ProtocolError):
                results[i].error = checked
                self.counters[f"rejected:{checked.code}"] += 1
            else:
                results[i].sample = checked
                good.append((i, checked))
        if good:
            idx = [i for i, _ in good]
            self._answer(_Burst.of_samples([s for _, s in good], idx), results)

    def _layout(self, msg: dict, limits: P.Limits) -> P.FieldLayout | None:
        """A plain state's field layout (the last one, if it fits), if its shapes are the
        engine's field shapes (a field of another shape, nil among them, takes the full
        check)."""
        layout = self._last_layout
        if layout is None or layout.limits is not limits or not layout.fits(msg):
            layout = P.FieldLayout.of(msg, limits)
            if layout is None:
                return None
        if not self._fits_engine(layout):
            return None
        self._last_layout = layout
        return layout

    def _fits_engine(self, layout: P.FieldLayout) -> bool:
        """Whether a layout's shapes are those the engine fixed for its fields."""
        for name, shape in layout.shapes.items():
            fixed = self.sup.field_shape(name)
            if fixed is not None and fixed != shape:
                return False
        return True

    def process_batch(self, batch: P.BatchSample, events: bool = True, packed: bool = False):
        """Evaluate one batch message: its rows, one per environment, as one burst.

        Returns (feedback map for the accepted rows or None, errors in row order, events): the
        feedback is the `cep/batch/<group>/feedback` form (`P.batch_feedback`), without
        `fired` and `active` when the batch said `"detail": false`; the events are not made
        (an empty list) when `events` is False. With `packed`, `fired` and `active` come
        already in msgpack (send the map with `P.pack_map`).
        """
        n = len(batch)
        self.counters["samples_in"] += n
        self._now = self.clock()
        self._group_seen[batch.group] = self._now
        results = [Result(None, error=batch.errors.get(i)) for i in range(n)]
        slots = self._batch_members(batch, results)
        for r in results:
            if r.error is not None:
                self.counters[f"rejected:{r.error.code}"] += 1
        keep = [i for i, r in enumerate(results) if r.error is None]
        parts = []
        if keep:
            pick = np.asarray(keep, dtype=np.intp) if len(keep) < n else slice(None)
            whole = batch.action
            burst = _Burst(
                "batch", [batch.env[i] for i in keep], batch.episode[pick], batch.step[pick],
                batch.seq[pick], batch.t[pick], batch.reset[pick], keep,
                fields={k: v[pick] for k, v in batch.fields.items()},
                whole=None if whole is None else whole[pick],
                make_sample=lambda j: batch.sample(keep[j]),
                slots=None if slots is None else slots[pick],
            )  # fmt: skip
            parts = self._answer(burst, results, want_messages=False)
        errors = [e for r in results for e in (*r.warnings, r.error) if e is not None]
        if not parts:
            return None, errors, []
        message = P.batch_feedback(
            [(p.fb, p.env, p.seq) for p in parts], batch.group, batch.detail, packed
        )
        if not events:
            return message, errors, []
        made = [m for p in parts for m in P.event_messages(p.fb, p.env, self.skip_events)]
        return message, errors, made

    def _batch_members(self, batch: P.BatchSample, results: list[Result]):
        """Reject the rows of environments outside the batch's group (unknown_env) and the
        repeats of an environment within the batch. A group's environments are the
        well-typed ids of its first batch; a group sends the same ones batch after batch, so
        its env list is compared with the last one (one C-level list comparison) first, and
        their engine rows are returned (else None: looked up as the rows are checked)."""
        known = self._group_rows.get(batch.group)
        if known is not None and known[0] == batch.env and not batch.errors:
            return known[1]
        members = self.groups.get(batch.group)
        if members is None:
            members = self.groups[batch.group] = {
                str(e) for e in batch.env if type(e) in (int, str)
            }  # fmt: skip
        seen: set[str] = set()
        for i, env in enumerate(batch.env):
            if results[i].error is not None:
                continue
            key = str(env)  # identity: its text (see `slot`)
            if key not in members:
                results[i].error = P.ProtocolError(
                    P.UNKNOWN_ENV,
                    f"env {P.shown(env)} is not in batch group {P.shown(batch.group)} (its "
                    "environments are those of its first batch)",
                    int(batch.seq[i]),
                    env,
                )
            elif key in seen:
                results[i].error = P.ProtocolError(
                    P.BAD_SHAPE, f"env {P.shown(env)} appears twice in the batch",
                    int(batch.seq[i]), env,
                )  # fmt: skip
            seen.add(key)
        if all(r.error is None for r in results):
            slots = np.array([self.slot(e) for e in batch.env], dtype=np.int64)
            if (slots >= 0).all():  # (a refused environment is refused at admission)
                self._group_rows[batch.group] = (list(batch.env), slots)
            return slots
        return None

    # --------------------------------------------------------------------------- admission
    def _answer(self, burst: _Burst, results: list[Result], want_messages: bool = True):
        """Check, evaluate and commit a burst of distinct environments; each row's answer goes
        to `results[origin]`. Returns the successful ticks (`_Part`s), in row order.

        The check (environments, seq, shapes, the action) changes nothing; the tick of the
        accepted rows follows, and only a tick that succeeded commits their seqs, counters and
        answers. A check or a tick that fails is tried again on each half of the burst: a
        lone sample whose tick still fails gets an evaluation_error (its seq taken, as a state
        checked alone has it), one whose check fails an internal_error."""
        try:
            verdict = self._check(burst)
        except Exception as exc:  # noqa: BLE001 - whose it is, each half finds
            if len(burst) > 1:
                return self._halves(burst, np.arange(len(burst)), results, want_messages)
            r = results[burst.origin[0]]
            r.error = internal_error(exc, _seq_of(burst), burst.env[0])
            self.counters[f"rejected:{P.INTERNAL}"] += 1
            return []
        errors, accepted, gaps, last = verdict
        for j, error in errors.items():
            results[burst.origin[j]].error = error
            self.counters[f"rejected:{error.code}"] += 1
        if not len(accepted):
            return []
        seq = burst.seq
        single = len(accepted) == 1
        if single:  # a lone sample's seq is taken whether its tick succeeds or not
            self._commit(burst, accepted, gaps, last, results)
        try:
            fb = self._tick(burst, accepted)
        except Exception as exc:  # noqa: BLE001 - one sample's data, not the daemon's end
            if not single:  # nothing committed: each half on its own finds whose it was
                return self._halves(burst, accepted, results, want_messages)
            j = int(accepted[0])
            r = results[burst.origin[j]]
            r.error = P.ProtocolError(
                P.EVALUATION, _evaluation_problem(exc), int(seq[j]), burst.env[j]
            )
            self.counters[f"rejected:{P.EVALUATION}"] += 1
            return []
        if not single:
            self._commit(burst, accepted, gaps, last, results)
        all_rows = len(accepted) == len(burst)
        env = burst.env if all_rows else [burst.env[j] for j in accepted.tolist()]
        origin = burst.origin if all_rows else [burst.origin[j] for j in accepted.tolist()]
        seqs = seq if all_rows else seq[accepted]
        self.counters["feedback_out"] += len(accepted)
        if want_messages:
            self._messages(fb, seqs, env, origin, results)
        return [_Part(fb, origin, env, seqs)]

    def _halves(self, burst: _Burst, rows: np.ndarray, results, want_messages) -> list:
        half = len(rows) // 2
        return [
            p
            for part in (rows[:half], rows[half:])
            for p in self._answer(burst.rows(part), results, want_messages)
        ]

    def _messages(self, fb, seqs: np.ndarray, env: list, origin: list, results) -> None:
        """Each row's feedback and events into its result. The tick is done (the engine moved
        on): a row whose messages cannot be made gets an internal_error, the others theirs."""
        try:
            messages = P.feedback_messages(fb, seqs.tolist(), env)
            events = P.event_lists(fb, env, self.skip_events)
        except Exception:  # noqa: BLE001 - row by row, to find whose it is
            for k, i in enumerate(origin):
                try:
                    message = P.feedback_message(fb, k, int(seqs[k]), env[k])
                    evs = [
                        ev for ev in P.event_messages(fb, env, self.skip_events)
                        if ev["env"] is env[k]
                    ]  # fmt: skip
                except Exception as exc:  # noqa: BLE001
                    results[i].error = internal_error(exc, int(seqs[k]), env[k])
                    self.counters["feedback_out"] -= 1
                    self.counters[f"rejected:{P.INTERNAL}"] += 1
                    continue
                results[i].feedback, results[i].events = message, evs
            return
        for i, message, evs in zip(origin, messages, events, strict=True):
            results[i].feedback, results[i].events = message, evs

    def _check(self, burst: _Burst):
        """The rejections of a burst (row -> error), its accepted rows, those of them with a
        seq gap, and the last accepted seq of each row; nothing is changed but when each
        environment was last heard from (a rejected sample counts too). An environment
        that starts a new episode with `reset` starts its seq afresh (docs/protocol.md)."""
        if burst.slots is None:
            burst.slots = np.array([self.slot(e) for e in burst.env], dtype=np.int64)
        slots, seq = burst.slots, burst.seq
        last = self._last_seq(slots)
        self._seen[slots[slots >= 0]] = self._now  # it sent something, accepted or not
        known = last != _NO_SEQ
        if burst.reset.any():  # a restarting agent: reset and another episode than the last
            restart = burst.reset & (burst.episode != self._episode[np.maximum(slots, 0)])
            known &= ~restart
        repeat = known & (seq <= last)
        refused = slots < 0
        bad_shape, reasons = self._shape_problems(burst)
        rejected = repeat | bad_shape | refused
        errors: dict[int, P.ProtocolError] = {}
        for j in np.flatnonzero(rejected).tolist():
            if refused[j]:
                errors[j] = P.ProtocolError(
                    P.TOO_MANY_ENVS,
                    f"env {P.shown(burst.env[j])} is new and the supervisor already serves "
                    f"its limit of {self.max_envs} environments",
                    int(seq[j]), burst.env[j],
                )  # fmt: skip
            elif repeat[j]:  # a repeat before a bad shape, as the checks go one by one
                errors[j] = _seq_problem(int(seq[j]), int(last[j]), burst.env[j])
            else:
                errors[j] = P.ProtocolError(P.BAD_SHAPE, reasons[j], int(seq[j]), burst.env[j])
        accepted = np.flatnonzero(~rejected)
        gaps = accepted[(known & (seq > last + 1))[accepted]]
        return errors, accepted, gaps, last

    def _last_seq(self, slots: np.ndarray) -> np.ndarray:
        """The last accepted seq of each row (_NO_SEQ for none or a refused one)."""
        self._rows(int(slots.max(initial=0)) + 1)
        return np.where(slots >= 0, self._last[np.maximum(slots, 0)], _NO_SEQ)

    def _commit(self, burst: _Burst, accepted, gaps, last, results) -> None:
        """Take the accepted rows' seqs and episodes; their gaps are reported."""
        rows = burst.slots[accepted]
        self._last[rows] = burst.seq[accepted]
        self._episode[rows] = burst.episode[accepted]
        for j in gaps.tolist():
            gap = _seq_problem(int(burst.seq[j]), int(last[j]), burst.env[j])
            results[burst.origin[j]].warnings.append(gap)
            self.counters["gaps"] += 1

    def _shape_problems(self, burst: _Burst) -> tuple[np.ndarray, dict[int, str]]:
        """Which rows' fields or action do not fit the model's shapes (bad_shape), and why.
        A batch's columns fit or not as a whole; plain states' fields fit by their layout."""
        n = len(burst)
        reasons: dict[int, str] = {}
        if burst.kind == "batch":
            why = None
            try:
                self.sup.check_fields({k: v[0] for k, v in burst.fields.items()})
            except EvaluationError as exc:
                why = str(exc)
            if why is None and burst.whole is not None:
                why = self._action_problem(burst.whole[0])
            if why is None:
                return np.zeros(n, dtype=bool), reasons
            return np.ones(n, dtype=bool), dict.fromkeys(range(n), why)
        for j, action in enumerate(burst.actions):
            why = self._action_problem(action)
            if why is not None:
                reasons[j] = why
        if burst.kind == "samples":
            for j, sample in enumerate(burst.samples):
                try:
                    self.sup.check_fields(sample.fields)
                except EvaluationError as exc:
                    reasons[j] = str(exc)  # (the fields' reason before the action's)
        bad = np.zeros(n, dtype=bool)
        bad[list(reasons)] = True
        return bad, reasons

    def _action_problem(self, action) -> str | None:
        if action is None or np.shape(action) == (self.sup.n_actions,):
            return None
        return (
            f"field 'action' has {np.size(action)} components, the model {self.sup.n_actions} "
            f"({', '.join(self.sup.model.action_names)})"
        )

    def _tick(self, burst: _Burst, accepted: np.ndarray):
        """One engine tick over the accepted rows."""
        rows = slice(None) if len(accepted) == len(burst) else accepted
        if burst.fields is not None:
            fields = {name: col[rows] for name, col in burst.fields.items()}
        else:
            fields = self._stack_fields([burst.samples[j] for j in accepted.tolist()])
        return self.sup.step(
            fields,
            step=burst.step[rows],
            episode=burst.episode[rows],
            t=burst.t[rows],
            reset=burst.reset[rows],
            env=burst.slots[rows],
        )

    def _stack_fields(self, samples: list[P.StateSample]) -> dict[str, np.ndarray]:
        """The samples' fields as batch arrays, NaN where a sample lacks one. A field whose
        shape is not fixed yet must have one shape in all of them (else ValueError)."""
        n = len(samples)
        fields = {}
        if n == 1:  # lock-step: views of the sample's arrays
            for name, value in samples[0].fields.items():
                shape = self.sup.field_shape(name)
                if shape is not None and _missing(value):
                    value = np.full(shape, np.nan)
                fields[name] = value[None]
            return fields
        for name in {name for s in samples for name in s.fields}:
            values = [s.fields.get(name) for s in samples]
            shape = self.sup.field_shape(name)
            if shape is None:  # not fixed yet: the first successful tick fixes it
                shapes = {v.shape for v in values if v is not None and not _missing(v)}
                if len(shapes) > 1:
                    raise ValueError(f"field {name!r} comes in shapes {sorted(shapes)}")
                shape = shapes.pop() if shapes else ()
            if all(v is not None and v.shape == shape for v in values):
                fields[name] = np.stack(values)  # the common case: every sample has it
                continue
            arr = np.full((n,) + shape, np.nan)  # missing (or null) in some: NaN there
            for i, value in enumerate(values):
                if value is not None and not _missing(value):
                    arr[i] = value
            fields[name] = arr
        return fields


def _seq_of(burst: _Burst) -> int | None:
    """The seq of a burst's first row, for an error message."""
    try:
        return int(burst.seq[0])
    except Exception:  # noqa: BLE001
        return None
