"""From a stream of state messages to feedback messages: the part the daemon and replay share.

A `Session` owns one `Supervisor`, maps the senders' environment ids to engine rows, checks
`seq` order per environment, and evaluates samples in micro-batches (each environment at most
once per batch, so per-environment order is kept while independent environments share one
vectorised tick). Bad samples become errors for that sample alone.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from . import protocol as P
from .engine import Supervisor
from .feedback import TERMINATE_NAMES
from .kernels import EvaluationError

log = logging.getLogger("cep_supervisor.session")

_NO_SEQ = np.iinfo(np.int64).min  # no sample accepted yet
_TERMINATE_NAMES = np.array(TERMINATE_NAMES, dtype=object)  # indexed by a whole column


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
    """Why a tick failed, for the error of the samples it held. The engine's own checks raise
    EvaluationError or ValueError; anything else (a Python observer's KeyError, numpy's
    IndexError on a field of another rank) is still those samples' problem and not the other
    environments': it is named by its type, and its traceback logged once per type."""
    if isinstance(exc, EvaluationError | ValueError):
        return str(exc)
    if type(exc) not in _logged_kinds:
        _logged_kinds.add(type(exc))
        log.warning("a sample's evaluation raised %s", type(exc).__name__, exc_info=exc)
    return f"{type(exc).__name__}: {exc}"


def _missing(value: np.ndarray) -> bool:
    """nil (a NaN number): missing data, which fits a field of any shape."""
    return value.shape == () and bool(np.isnan(value))


class _OtherShape(ValueError):
    """A field of another shape than the one fixed since the sample was admitted (by an
    earlier tick of the same call): the sample is bad_shape."""


def _in_shape(name: str, value: np.ndarray, shape: tuple) -> np.ndarray:
    """The value as `shape`: itself, or NaN for nil (missing data fits any shape)."""
    if value.shape == shape:
        return value
    if _missing(value):
        return np.full(shape, np.nan)
    raise _OtherShape(f"field {name!r}: expected shape {list(shape)}, got {list(value.shape)}")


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


class Session:
    def __init__(self, supervisor: Supervisor, skip_events: tuple[str, ...] = ()):
        self.sup = supervisor
        self.skip_events = skip_events  # event kinds nobody wants (e.g. "update")
        self.slots: dict[str, int] = {}  # environment (as text) -> engine row
        self.groups: dict[str, set] = {}  # batch group -> its environments, as text
        # batch group -> its last env list with every row valid, their slots, all distinct?
        self._group_rows: dict[str, tuple[list, np.ndarray, bool]] = {}
        self._last = np.full(16, _NO_SEQ, dtype=np.int64)  # last accepted seq, per slot
        self._last_layout: P.FieldLayout | None = None  # of the last plain states
        self.counters: Counter = Counter()

    def _last_seq(self, slots: np.ndarray) -> np.ndarray:
        """The last accepted seq of each slot (_NO_SEQ for none), growing the table."""
        top = int(slots.max(initial=0)) + 1
        if top > len(self._last):
            grown = np.full(max(top, 2 * len(self._last)), _NO_SEQ, dtype=np.int64)
            grown[: len(self._last)] = self._last
            self._last = grown
        return np.where(slots >= 0, self._last[np.maximum(slots, 0)], _NO_SEQ)

    def _seq_order(self, slots: np.ndarray, seq: np.ndarray):
        """(last accepted seq, repeat, gap) per row: a seq at or before its slot's last is a
        repeat, one past the next a gap (a slot with none accepted yet has neither)."""
        last = self._last_seq(slots)
        known = last != _NO_SEQ
        return last, known & (seq <= last), known & (seq > last + 1)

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

    def _admit(self, sample: P.StateSample) -> Result:
        """Seq and shape checks for one sample; an error Result, or an accepted one."""
        result = Result(sample)
        slot = self.slot(sample.env)
        if slot >= len(self._last):
            self._last_seq(np.array([slot]))  # grows the table
        last = int(self._last[slot])
        problem = _seq_problem(sample.seq, last, sample.env)
        if problem is not None and problem.code == P.SEQ_REPEAT:
            result.error = problem
            return result
        why = self._shape_problem(sample.fields, sample.action)
        if why is not None:
            result.error = P.ProtocolError(P.BAD_SHAPE, why, sample.seq, sample.env)
            return result
        if problem is not None:  # a gap: reported, and the sample is accepted
            result.warnings.append(problem)
            self.counters["gaps"] += 1
        self._last[slot] = sample.seq
        return result

    def _shape_problem(self, fields: dict, action: np.ndarray | None) -> str | None:
        """Why one sample's fields or action do not fit the model's shapes (bad_shape), or
        None."""
        try:
            self.sup.check_fields(fields)
        except EvaluationError as exc:
            return str(exc)
        if action is not None and action.shape != (self.sup.n_actions,):
            return (
                f"field 'action' has {action.size} components, the model "
                f"{self.sup.n_actions} ({', '.join(self.sup.model.action_names)})"
            )
        return None

    def process(self, samples: list[P.StateSample]) -> list[Result]:
        """Evaluate samples in their order; one Result per sample, in the same order."""
        results = [self._admit(s) for s in samples]
        self.counters["samples_in"] += len(samples)
        batch: list[Result] = []
        envs: set = set()
        for r in results:
            if r.error is not None:
                self.counters[f"rejected:{r.error.code}"] += 1
                continue
            env = str(r.sample.env)  # its identity (see `slot`)
            if env in envs:
                self._evaluate(batch)
                batch, envs = [], set()
            batch.append(r)
            envs.add(env)
        if batch:
            self._evaluate(batch)
        return results

    def process_states(
        self, states: list[tuple[str, object]], limits: P.Limits | None = None,
        keep_samples: bool = False,
    ) -> list[Result]:  # fmt: skip
        """Check and evaluate decoded state maps, each with the env of the key it came on, in
        their order: one Result per state, the same as `parse_keyed_state` on each and then
        `process`. Consecutive plain states (`P.plain_envelope`, one `P.FieldLayout`) of
        distinct environments reach the engine as batch columns, without decoding each array
        or making a StateSample (`keep_samples` makes their samples anyway, e.g. for a
        timeline); every other state, and a lone state, takes the full check."""
        limits = limits or P.Limits()
        if len(states) == 1:  # a lone state (a lock-step query): columns of one cost more
            return self._process_parsed([_parsed(*states[0], limits)])
        out: list[Result] = []
        plain: list[tuple[tuple, dict]] = []  # a run of plain states, distinct environments
        envs: set[str] = set()
        layout = None
        parsed: list = []  # fully checked states (StateSample or ProtocolError), in order
        for key_env, msg in states:
            envelope = P.plain_envelope(msg, key_env, limits)
            if envelope is not None:
                if plain and (key_env in envs or not layout.fits(msg)):
                    out += self._evaluate_plain(plain, layout, keep_samples)
                    plain, envs = [], set()
                if not plain:
                    layout = self._layout(msg, limits)
                    if layout is not None and parsed:  # they may fix a field's shape: first
                        out += self._process_parsed(parsed)
                        parsed = []
                        layout = self._layout(msg, limits)  # against the shapes now fixed
                if layout is not None:
                    plain.append((envelope, msg))
                    envs.add(key_env)
                    continue
            if plain:
                out += self._evaluate_plain(plain, layout, keep_samples)
                plain, envs = [], set()
            parsed.append(_parsed(key_env, msg, limits))
        if plain:
            out += self._evaluate_plain(plain, layout, keep_samples)
        if parsed:
            out += self._process_parsed(parsed)
        return out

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

    def _process_parsed(self, parsed: list) -> list[Result]:
        """`process` for the samples among `parsed`; its errors become error Results."""
        results = iter(self.process([s for s in parsed if isinstance(s, P.StateSample)]))
        out = []
        for s in parsed:
            if isinstance(s, P.StateSample):
                out.append(next(results))
                continue
            self.counters["samples_in"] += 1
            self.counters[f"rejected:{s.code}"] += 1
            out.append(Result(None, error=s))
        return out

    def _evaluate_plain(
        self, plain: list[tuple[tuple, dict]], layout: P.FieldLayout, keep_samples: bool
    ) -> list[Result]:
        """Plain states of distinct environments: the checks of `_admit` and one engine tick,
        over columns."""
        k = len(plain)
        msgs = [m for _, m in plain]
        env_ids, episode, step, seq, t, reset = map(list, zip(*(e for e, _ in plain), strict=True))
        slots = np.array([self.slot(e) for e in env_ids], dtype=np.int64)
        seq_arr = np.array(seq, dtype=np.int64)
        last, repeat, gap = self._seq_order(slots, seq_arr)
        actions = [m.get("action") for m in msgs]
        n_act = self.sup.n_actions
        bad_action = np.array([a is not None and len(a) != n_act for a in actions], dtype=bool)
        results = [Result(None) for _ in env_ids]
        self.counters["samples_in"] += k
        for j in np.flatnonzero(repeat | gap | bad_action).tolist():
            r = results[j]
            if repeat[j]:
                r.error = _seq_problem(seq[j], int(last[j]), env_ids[j])
            elif bad_action[j]:
                why = self._shape_problem({}, np.array(actions[j], dtype=np.float64))
                r.error = P.ProtocolError(P.BAD_SHAPE, why, seq[j], env_ids[j])
            else:  # a gap: reported, and the sample is accepted
                r.warnings.append(_seq_problem(seq[j], int(last[j]), env_ids[j]))
                self.counters["gaps"] += 1
                continue
            self.counters[f"rejected:{r.error.code}"] += 1
        accepted = ~(repeat | bad_action)
        self._last[slots[accepted]] = seq_arr[accepted]
        fields = layout.columns(msgs)

        def sample(j: int) -> P.StateSample:
            action = actions[j]
            return P.StateSample(
                env_ids[j], episode[j], step[j], seq[j], t[j],
                {name: col[j] for name, col in fields.items()},
                None if action is None else np.array(action, dtype=np.float64), reset[j],
            )  # fmt: skip

        if keep_samples:
            for j, r in enumerate(results):
                r.sample = sample(j)
        idx = np.flatnonzero(accepted)
        if not len(idx):
            return results
        rows = slice(None) if len(idx) == k else idx
        try:
            fb = self.sup.step(
                {name: col[rows] for name, col in fields.items()},
                step=np.array(step, dtype=np.float64)[rows],
                episode=np.array(episode, dtype=np.int64)[rows],
                t=np.array([np.nan if x is None else x for x in t])[rows],
                reset=np.array(reset, dtype=bool)[rows],
                env=slots[rows],
            )
        except Exception:  # noqa: BLE001 - whatever it was, each sample alone finds whose
            for j in idx.tolist():  # as `_evaluate` does: each sample alone
                r = results[j]
                r.sample = r.sample or sample(j)
                self._evaluate([r])
            return results
        ids = env_ids if len(idx) == k else [env_ids[j] for j in idx.tolist()]
        messages = fb.messages(seq_arr[rows].tolist(), ids)
        events = fb.event_lists(ids, self.skip_events)
        for j, message, evs in zip(idx.tolist(), messages, events, strict=True):
            results[j].feedback = message
            results[j].events = evs
        self.counters["feedback_out"] += len(idx)
        return results

    def _evaluate(self, batch: list[Result]) -> None:
        """One engine tick for samples of distinct environments. If it fails, each sample is
        evaluated alone, so that one bad sample costs no other its feedback (a failed tick
        changes no engine state)."""
        n = len(batch)
        samples = [r.sample for r in batch]
        try:
            fields = self._stack_fields(samples)
            fb = self.sup.step(
                fields,
                step=np.array([s.step for s in samples], dtype=np.float64),
                episode=np.array([s.episode for s in samples], dtype=np.int64),
                t=np.array([np.nan if s.t is None else s.t for s in samples]),
                reset=np.array([s.reset for s in samples], dtype=bool),
                env=np.array([self.slot(s.env) for s in samples], dtype=np.int64),
            )
        except Exception as exc:  # noqa: BLE001 - one sample's data, not the daemon's end
            if n > 1:
                for r in batch:
                    self._evaluate([r])
                return
            r = batch[0]
            code = P.BAD_SHAPE if isinstance(exc, _OtherShape) else P.EVALUATION
            r.error = P.ProtocolError(code, _evaluation_problem(exc), r.sample.seq, r.sample.env)
            self.counters[f"rejected:{code}"] += 1
            return
        for i, r in enumerate(batch):
            r.feedback = fb.message(i, seq=r.sample.seq, env=r.sample.env)
        for ev in fb.events(self.skip_events):
            msg = ev.to_message()
            msg["env"] = batch[ev.env].sample.env
            batch[ev.env].events.append(msg)
        self.counters["feedback_out"] += n

    def _stack_fields(self, samples: list[P.StateSample]) -> dict[str, np.ndarray]:
        """The samples' fields as batch arrays, NaN where a sample lacks one. A field whose
        shape is not fixed yet must have one shape in all of them (else ValueError)."""
        n = len(samples)
        fields = {}
        if n == 1:  # lock-step: views of the sample's arrays
            for name, value in samples[0].fields.items():
                shape = self.sup.field_shape(name)
                fields[name] = (value if shape is None else _in_shape(name, value, shape))[None]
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
                if value is not None:
                    arr[i] = _in_shape(name, value, shape)
            fields[name] = arr
        return fields

    def _batch_slots(self, batch: P.BatchSample, valid: np.ndarray):
        """(slot per row, -1 where the row is rejected; unknown-environment errors; whether the
        environments are distinct). A group sends the same environments batch after batch: its
        env list is compared with the last one (one C-level list comparison) instead of
        looking up every id."""
        known = self._group_rows.get(batch.group)
        if known is not None and known[0] == batch.env:
            return np.where(valid, known[1], -1), [], known[2]
        members = self.groups.get(batch.group)
        if members is None:  # a group's environments are the well-typed ids of its first batch
            members = self.groups[batch.group] = {
                str(e) for e in batch.env if type(e) in (int, str)
            }  # fmt: skip
        errors = []
        for i, env in enumerate(batch.env):
            if valid[i] and str(env) not in members:  # identity: its text (see `slot`)
                errors.append(
                    P.ProtocolError(
                        P.UNKNOWN_ENV,
                        f"env {env!r} is not in batch group {batch.group!r} (its "
                        "environments are those of its first batch)",
                        int(batch.seq[i]),
                        env,
                    )
                )
                valid[i] = False
        slots = np.array(
            [self.slot(e) if valid[i] else -1 for i, e in enumerate(batch.env)], dtype=np.int64
        )
        n = len(slots)
        distinct = len(np.unique(slots)) == n
        if valid.all():
            self._group_rows[batch.group] = (list(batch.env), slots, distinct)
        return slots, errors, distinct

    def process_batch(self, batch: P.BatchSample, events: bool = True, packed: bool = False):
        """Evaluate one batch message in one engine call.

        Returns (feedback map for the accepted rows or None, errors, events): the feedback is the
        `cep/batch/<group>/feedback` form, each key an array or list over the accepted rows,
        without `fired` and `active` when the batch said `"detail": false`; the events are not
        made (an empty list) when `events` is False. With `packed`, `fired` and `active` come
        already in msgpack (`P.Packed`, each distinct row value packed once), and the map is
        packed with `P.pack_map`: what the daemon sends, without a list per row.
        """
        errors = list(batch.errors.values())
        self.counters["samples_in"] += len(batch)
        n = len(batch)
        valid = np.ones(n, dtype=bool)
        valid[list(batch.errors)] = False
        slots, unknown, distinct = self._batch_slots(batch, valid)
        errors += unknown
        if distinct:  # each environment once (rejected rows, all -1, are not looked at)
            first = np.ones(n, dtype=bool)
        else:
            first = np.zeros(n, dtype=bool)
            first[np.unique(slots, return_index=True)[1]] = True
        seq = np.where(valid, batch.seq, 0).astype(np.int64)
        last, repeat, gap = self._seq_order(slots, seq)
        twice = valid & ~first
        why = self._shape_problem(  # a batch's columns: one shape for every row
            {k: v[0] for k, v in batch.fields.items()},
            None if batch.action is None else batch.action[0],
        )
        # as `_admit`: a repeat before a bad shape, and no gap for a batch of a bad shape (its
        # seq is not taken: the gap is reported with the next batch that is admitted)
        repeat, gap = valid & first & repeat, valid & first & gap & (why is None)
        for i in np.flatnonzero(twice | repeat | gap):
            env, s = batch.env[i], int(seq[i])
            if twice[i]:
                errors.append(
                    P.ProtocolError(P.BAD_SHAPE, f"env {env!r} appears twice in the batch", s, env)
                )
                continue
            errors.append(_seq_problem(s, int(last[i]), env))
            self.counters["gaps"] += int(gap[i])
        keep = np.flatnonzero(valid & first & ~repeat).tolist()
        if why is not None:
            errors += [
                P.ProtocolError(P.BAD_SHAPE, why, int(batch.seq[i]), batch.env[i]) for i in keep
            ]
            keep = []
        for err in errors:
            if err.code != P.SEQ_GAP:
                self.counters[f"rejected:{err.code}"] += 1
        if not keep:
            return None, errors, []
        if len(keep) == n:  # the common case: every row accepted, no copies
            rows, envs = slice(None), batch.env
        else:
            rows, envs = np.array(keep), [batch.env[i] for i in keep]
        # the rows' seq is taken before the tick, as `_admit` takes a single state's: a row
        # whose evaluation fails has its gap reported once, not again with the next batch
        self._last[slots[rows]] = seq[rows]
        try:
            fb = self.sup.step(
                {k: v[rows] for k, v in batch.fields.items()},
                step=batch.step[rows],
                episode=batch.episode[rows].astype(np.int64),
                t=batch.t[rows],
                reset=batch.reset[rows],
                env=slots[rows],
            )
        except Exception as exc:  # noqa: BLE001 - the batch's data, not the daemon's end
            why = _evaluation_problem(exc)
            errors += [
                P.ProtocolError(P.EVALUATION, why, int(batch.seq[i]), batch.env[i]) for i in keep
            ]
            self.counters[f"rejected:{P.EVALUATION}"] += len(keep)
            return None, errors, []
        self.counters["feedback_out"] += len(keep)
        message = {  # numeric columns in the binary array form of SPEC 5
            "v": P.VERSION,
            "group": batch.group,
            "env": envs,
            "episode": P.encode_array(fb.episode),
            "step": P.encode_array(fb.step.astype(np.int64)),
            "seq": P.encode_array(batch.seq[rows].astype(np.int64)),
            "reward": P.encode_array(fb.reward),
            "has_reward": P.encode_array(fb.has_reward),
            "terminate": _TERMINATE_NAMES[fb.terminate].tolist(),
            "hint": P.encode_array(fb.hint.astype(np.int64)),
            "correction": P.encode_array(fb.correction),
        }
        if batch.detail:  # per-row lists: the costly part of a large batch's answer
            if packed:  # each distinct row value packed once
                message["fired"] = P.packed_rows(*fb.fired_table())
                message["active"] = P.packed_rows(*fb.active_table())
            else:
                message["fired"], message["active"] = fb.fired_lists(), fb.active_lists()
        return message, errors, fb.event_messages(envs, self.skip_events) if events else []
