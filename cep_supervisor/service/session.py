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
error, so that a bad sample never costs another environment its feedback.
"""

from __future__ import annotations

import logging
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


def _missing(value: np.ndarray) -> bool:
    """nil (a NaN number): missing data, which fits a field of any shape."""
    return value.shape == () and bool(np.isnan(value))


def _parsed(key_env: str, msg, limits: P.Limits) -> P.StateSample | P.ProtocolError:
    """The full check of one decoded state: its sample, or why it is rejected."""
    try:
        return P.parse_keyed_state(msg, key_env, limits)
    except P.ProtocolError as err:
        err.env = key_env if err.env is None else err.env
        return err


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
    def __init__(self, supervisor: Supervisor, skip_events: tuple[str, ...] = ()):
        self.sup = supervisor
        self.skip_events = skip_events  # event kinds nobody wants (e.g. "update")
        self.slots: dict[str, int] = {}  # environment (as text) -> engine row
        self.groups: dict[str, set] = {}  # batch group -> its environments, as text
        # batch group -> its last env list in which every row was valid and distinct, and
        # their engine rows
        self._group_rows: dict[str, tuple[list, np.ndarray]] = {}
        self._last = np.full(16, _NO_SEQ, dtype=np.int64)  # last accepted seq, per slot
        self._last_layout: P.FieldLayout | None = None  # of the last plain states
        self.counters: Counter = Counter()

    # --------------------------------------------------------------------------- environments
    def environments(self) -> int:
        """How many environments have had a sample accepted."""
        return int(np.count_nonzero(self._last != _NO_SEQ))

    def slot(self, env) -> int:
        """The engine row of an environment. Its identity is its text, as in its key
        expression: `0` and `"0"` are the same environment `cep/0`."""
        key = str(env)
        slot = self.slots.get(key)
        if slot is None:
            slot = self.slots[key] = len(self.slots)
        return slot

    def _last_seq(self, slots: np.ndarray) -> np.ndarray:
        """The last accepted seq of each slot (_NO_SEQ for none), growing the table."""
        top = int(slots.max(initial=0)) + 1
        if top > len(self._last):
            grown = np.full(max(top, 2 * len(self._last)), _NO_SEQ, dtype=np.int64)
            grown[: len(self._last)] = self._last
            self._last = grown
        return np.where(slots >= 0, self._last[np.maximum(slots, 0)], _NO_SEQ)

    # --------------------------------------------------------------------------- the inputs
    def process(self, samples: list[P.StateSample]) -> list[Result]:
        """Evaluate checked samples in their order; one Result per sample, in that order."""
        self.counters["samples_in"] += len(samples)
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
        results: list[Result] = [Result(None) for _ in states]
        if len(states) == 1:  # a lone state (a lock-step query): columns of one cost more
            states_iter = [(0, None, states[0])]
        else:
            states_iter = [
                (i, P.plain_envelope(msg, key_env, limits), (key_env, msg))
                for i, (key_env, msg) in enumerate(states)
            ]
        plain: list[tuple[int, tuple, dict]] = []  # a run of plain states of one layout
        parsed: list[tuple[int, P.StateSample]] = []  # a run of fully checked states
        envs: set[str] = set()  # the environments of the run
        layout = None
        for i, envelope, (key_env, msg) in states_iter:
            if envelope is not None:
                if plain and key_env not in envs and layout.fits(msg):
                    plain.append((i, envelope, msg))  # the run goes on
                    envs.add(key_env)
                    continue
                if self._layout(msg, limits) is not None:  # a new run of plain states
                    self._flush(plain, parsed, layout, results, keep_samples, limits)
                    plain, parsed, envs = [], [], set()
                    layout = self._layout(msg, limits)  # against the shapes they fixed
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
        self._answer(burst, results)

    def _layout(self, msg: dict, limits: P.Limits) -> P.FieldLayout | None:
        """A plain state's field layout (the last one, if it fits), if its shapes are the
        engine's field shapes (a field of another shape, nil among them, takes the full
        check)."""
        layout = self._last_layout
        if layout is None or layout.limits is not limits or not layout.fits(msg):
            layout = P.FieldLayout.of(msg, limits)
            if layout is None:
                return None
        for name, shape in layout.shapes.items():
            fixed = self.sup.field_shape(name)
            if fixed is not None and fixed != shape:
                return None
        self._last_layout = layout
        return layout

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
                    f"env {env!r} is not in batch group {batch.group!r} (its "
                    "environments are those of its first batch)",
                    int(batch.seq[i]),
                    env,
                )
            elif key in seen:
                results[i].error = P.ProtocolError(
                    P.BAD_SHAPE, f"env {env!r} appears twice in the batch", int(batch.seq[i]), env
                )
            seen.add(key)
        if all(r.error is None for r in results):
            slots = np.array([self.slot(e) for e in batch.env], dtype=np.int64)
            self._group_rows[batch.group] = (list(batch.env), slots)
            return slots
        return None

    # --------------------------------------------------------------------------- admission
    def _answer(self, burst: _Burst, results: list[Result], want_messages: bool = True):
        """Check, evaluate and commit a burst of distinct environments; each row's answer goes
        to `results[origin]`. Returns the successful ticks (`_Part`s), in row order.

        The check (seq, shapes, the action) changes nothing; the tick of the accepted rows
        follows, and only a tick that succeeded commits their seqs, counters and answers. A
        tick that fails is tried again on each half of the burst: a lone sample that still
        fails gets an evaluation_error (its seq taken, as a state checked alone has it)."""
        if burst.slots is None:
            burst.slots = np.array([self.slot(e) for e in burst.env], dtype=np.int64)
        slots, seq = burst.slots, burst.seq
        last = self._last_seq(slots)
        known = last != _NO_SEQ
        repeat = known & (seq <= last)
        bad_shape, reasons = self._shape_problems(burst)
        rejected = repeat | bad_shape
        for j in np.flatnonzero(rejected).tolist():
            r = results[burst.origin[j]]
            if repeat[j]:  # a repeat before a bad shape, as the checks go one by one
                r.error = _seq_problem(int(seq[j]), int(last[j]), burst.env[j])
            else:
                r.error = P.ProtocolError(P.BAD_SHAPE, reasons[j], int(seq[j]), burst.env[j])
            self.counters[f"rejected:{r.error.code}"] += 1
        accepted = np.flatnonzero(~rejected)
        if not len(accepted):
            return []
        gaps = accepted[(known & (seq > last + 1))[accepted]]
        single = len(accepted) == 1
        if single:  # a lone sample's seq is taken whether its tick succeeds or not
            self._commit(burst, accepted, gaps, last, results)
        try:
            fb = self._tick(burst, accepted)
        except Exception as exc:  # noqa: BLE001 - one sample's data, not the daemon's end
            if not single:  # nothing committed: each half on its own finds whose it was
                half = len(accepted) // 2
                return [
                    p
                    for part in (accepted[:half], accepted[half:])
                    for p in self._answer(burst.rows(part), results, want_messages)
                ]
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
            messages = P.feedback_messages(fb, seqs.tolist(), env)
            events = P.event_lists(fb, env, self.skip_events)
            for i, message, evs in zip(origin, messages, events, strict=True):
                results[i].feedback, results[i].events = message, evs
        return [_Part(fb, origin, env, seqs)]

    def _commit(self, burst: _Burst, accepted, gaps, last, results) -> None:
        """Take the accepted rows' seqs; their gaps are reported."""
        self._last[burst.slots[accepted]] = burst.seq[accepted]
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
