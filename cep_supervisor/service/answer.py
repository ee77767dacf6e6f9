"""What the session made of the states it admitted: each row's `Result` (its feedback and
events, or its error, and its warnings) and the `Answer` of one `intake.Columns`, whose
documents (`documents.py`) are made when first asked for."""

from __future__ import annotations

from collections import Counter
from functools import cached_property

import numpy as np

from . import documents as D
from . import protocol as P
from .intake import Columns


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
