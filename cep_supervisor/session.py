"""From a stream of state messages to feedback messages: the part the daemon and replay share.

A `Session` owns one `Supervisor`, maps the senders' environment ids to engine rows, checks
`seq` order per environment, and evaluates samples in micro-batches (each environment at most
once per batch, so per-environment order is kept while independent environments share one
vectorised tick). Bad samples become errors for that sample alone.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from . import protocol as P
from .engine import Supervisor
from .kernels import EvaluationError


@dataclass
class Result:
    """What one input produced: a feedback (with its events) or an error."""

    sample: P.StateSample | None
    feedback: dict | None = None
    events: list = field(default_factory=list)
    error: P.ProtocolError | None = None
    warnings: list = field(default_factory=list)  # e.g. a seq gap; the sample is still accepted


class Session:
    def __init__(self, supervisor: Supervisor):
        self.sup = supervisor
        self.slots: dict[object, int] = {}
        self.last_seq: dict[object, int] = {}
        self.counters: Counter = Counter()

    def slot(self, env) -> int:
        slot = self.slots.get(env)
        if slot is None:
            slot = self.slots[env] = len(self.slots)
        return slot

    def _admit(self, sample: P.StateSample) -> Result:
        """Seq and shape checks for one sample; an error Result, or an accepted one."""
        result = Result(sample)
        last = self.last_seq.get(sample.env)
        if last is not None and sample.seq <= last:
            result.error = P.ProtocolError(
                P.SEQ_REPEAT,
                f"seq {sample.seq} repeats or precedes the last accepted seq {last}",
                sample.seq,
                sample.env,
            )
            return result
        try:
            self.sup.check_fields(sample.fields)
        except EvaluationError as exc:
            result.error = P.ProtocolError(P.BAD_SHAPE, str(exc), sample.seq, sample.env)
            return result
        if last is not None and sample.seq > last + 1:
            result.warnings.append(
                P.ProtocolError(
                    P.SEQ_GAP,
                    f"seq jumped from {last} to {sample.seq}: {sample.seq - last - 1} "
                    "sample(s) missing",
                    sample.seq,
                    sample.env,
                )
            )
            self.counters["gaps"] += 1
        self.last_seq[sample.env] = sample.seq
        return result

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
            if r.sample.env in envs:
                self._evaluate(batch)
                batch, envs = [], set()
            batch.append(r)
            envs.add(r.sample.env)
        if batch:
            self._evaluate(batch)
        return results

    def _evaluate(self, batch: list[Result]) -> None:
        n = len(batch)
        samples = [r.sample for r in batch]
        names = {name for s in samples for name in s.fields}
        fields = {}
        for name in names:
            shape = self.sup.field_shape(name) or ()
            arr = np.full((n,) + shape, np.nan)
            for i, s in enumerate(samples):
                value = s.fields.get(name)
                if value is not None:
                    arr[i] = value
            fields[name] = arr
        slots = np.array([self.slot(s.env) for s in samples], dtype=np.int64)
        t = np.array([np.nan if s.t is None else s.t for s in samples])
        try:
            fb = self.sup.step(
                fields,
                step=np.array([s.step for s in samples], dtype=np.float64),
                episode=np.array([s.episode for s in samples], dtype=np.int64),
                t=t,
                reset=np.array([s.reset for s in samples], dtype=bool),
                env=slots,
            )
        except (EvaluationError, ValueError) as exc:
            for r in batch:
                r.error = P.ProtocolError(P.EVALUATION, str(exc), r.sample.seq, r.sample.env)
                self.counters[f"rejected:{P.EVALUATION}"] += 1
            return
        for i, r in enumerate(batch):
            r.feedback = fb.message(i, seq=r.sample.seq, env=r.sample.env)
        for ev in fb.events():
            msg = ev.to_message()
            msg["env"] = batch[ev.env].sample.env
            batch[ev.env].events.append(msg)
        self.counters["feedback_out"] += n

    def process_batch(self, batch: P.BatchSample):
        """Evaluate one batch message in one engine call.

        Returns (feedback map for the accepted rows or None, errors, events): the feedback is the
        `cep/batch/<group>/feedback` form, each key an array or list over the accepted rows.
        """
        errors = list(batch.errors.values())
        self.counters["samples_in"] += len(batch)
        keep = []
        seen_envs = set()
        for i, env in enumerate(batch.env):
            if i in batch.errors:
                continue
            if env in seen_envs:
                errors.append(
                    P.ProtocolError(
                        P.BAD_SHAPE,
                        f"env {env!r} appears twice in the batch",
                        int(batch.seq[i]),
                        env,
                    )
                )
                continue
            seq = int(batch.seq[i])
            last = self.last_seq.get(env)
            if last is not None and seq <= last:
                errors.append(
                    P.ProtocolError(
                        P.SEQ_REPEAT,
                        f"seq {seq} repeats or precedes the last accepted seq {last}",
                        seq,
                        env,
                    )
                )
                continue
            if last is not None and seq > last + 1:
                errors.append(
                    P.ProtocolError(P.SEQ_GAP, f"seq jumped from {last} to {seq}", seq, env)
                )
                self.counters["gaps"] += 1
            seen_envs.add(env)
            keep.append(i)
        try:
            for name, arr in batch.fields.items():
                self.sup.check_fields({name: arr[0]})
        except EvaluationError as exc:
            errors += [
                P.ProtocolError(P.BAD_SHAPE, str(exc), int(batch.seq[i]), batch.env[i])
                for i in keep
            ]
            keep = []
        for err in errors:
            if err.code != P.SEQ_GAP:
                self.counters[f"rejected:{err.code}"] += 1
        if not keep:
            return None, errors, []
        rows = np.array(keep)
        envs = [batch.env[i] for i in keep]
        try:
            fb = self.sup.step(
                {k: v[rows] for k, v in batch.fields.items()},
                step=batch.step[rows],
                episode=batch.episode[rows].astype(np.int64),
                t=batch.t[rows],
                reset=batch.reset[rows],
                env=np.array([self.slot(e) for e in envs], dtype=np.int64),
            )
        except (EvaluationError, ValueError) as exc:
            errors += [
                P.ProtocolError(P.EVALUATION, str(exc), int(batch.seq[i]), batch.env[i])
                for i in keep
            ]
            self.counters[f"rejected:{P.EVALUATION}"] += len(keep)
            return None, errors, []
        for i in keep:
            self.last_seq[batch.env[i]] = int(batch.seq[i])
        self.counters["feedback_out"] += len(keep)
        message = {
            "v": P.VERSION,
            "group": batch.group,
            "env": envs,
            "episode": fb.episode.tolist(),
            "step": fb.step.astype(np.int64).tolist(),
            "seq": batch.seq[rows].astype(np.int64).tolist(),
            "reward": fb.reward.tolist(),
            "has_reward": fb.has_reward.tolist(),
            "terminate": [fb.terminate_name(j) for j in range(len(keep))],
            "hint": fb.hint.tolist(),
            "correction": fb.correction.tolist(),
            "fired": fb.fired_lists(),
            "active": fb.active_lists(),
        }
        events = []
        for ev in fb.events():
            msg = ev.to_message()
            msg["env"] = envs[ev.env]
            events.append(msg)
        return message, errors, events
