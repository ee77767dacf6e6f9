"""The sample-forming rule (former.py) on a chunk of a bag's messages at once (docs/ros2.md,
"Performance"): each sample's field is its topic's latest message before it, found for all
samples with one `searchsorted` over the topic's places in the chunk, the ages past `max_age`
and the episodes likewise as arrays, instead of a Python step per message.

`ChunkFormer.form` answers exactly what a `SampleFormer` taking the chunk's messages one by one
answers (the same samples, the same problems counted, the same state after it: the latest
values, the episode and its step, the fields' previous values), or None where the chunk needs
them taken one by one: a synchronised sample that is not complete at its own trigger message
(it waits, and what comes while it waits decides it), fields whose values come in several
shapes. The tests hold the two equal on streams of every kind.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cep_supervisor.service import protocol as P

from .cdr import Group
from .former import STAMP_TOLERANCE, SampleFormer, _Latest
from .paths import BAD_LENGTH, NO_MESSAGE, STALE, FieldProblem


@dataclass
class Chunk:
    """Consecutive messages of a bag: their log times (ns, every message read, also those
    that could not be read), each topic's readable messages as Groups with their places
    among them, and the fixed rate's ticks (ns) with the place of the message each comes
    before."""

    log_ns: np.ndarray
    topics: dict[str, list[tuple[np.ndarray, Group]]] = field(default_factory=dict)
    ticks: np.ndarray | None = None
    tick_places: np.ndarray | None = None


class _Unfit(Exception):
    """This chunk is formed message by message (see the module's docstring)."""


@dataclass
class _Column:
    """One source's messages in the chunk in their order, after the one it had before (row
    0: the former's latest, where it had one)."""

    places: np.ndarray  # (m,) the messages' places in the chunk
    values: np.ndarray  # (m + 1, *shape)
    ok: np.ndarray  # (m + 1,) False: did not fit (the value is missing data)
    stamps: np.ndarray  # (m + 1,) header stamps, NaN where none
    received: np.ndarray  # (m + 1,)
    had: bool  # row 0 is a message
    fresh0: bool  # ... received since the last sample
    missing: np.ndarray  # the source's missing data
    problems: list  # (place, code, detail) of the messages that did not fit


class ChunkFormer:
    """Forms the samples of chunks on a SampleFormer's state (see the module's docstring)."""

    def __init__(self, former: SampleFormer):
        self.former = former
        tmap = former.tmap
        self.tmap = tmap
        self.action = tmap.action if tmap.action is not None and tmap.action.topic else None
        self.sources = [*former.direct, *([self.action] if self.action else [])]
        self.synced = {s.name for s in former.synced}

    # ------------------------------------------------------------------------------ columns
    def _column(self, src, parts, received: np.ndarray) -> _Column:
        former = self.former
        want = former.shapes.get(src.name) if src.name != "action" else None
        missing = former._missing(src.name)
        places, values, oks, stamps, problems = [], [], [], [], []
        for where, group in parts:
            value, m = group.values[src.name], len(where)
            problem = None
            if isinstance(value, FieldProblem):
                problem = (value.code, f"{src.topic}: {value.detail}")
            elif want is not None and value.shape[1:] != tuple(want):
                problem = (
                    BAD_LENGTH,
                    f"{src.topic}: {src.topic} ({src.type}) {src.path.text} gives shape "
                    f"{list(value.shape[1:])}, the model's is {list(want)}",
                )  # fmt: skip
            if problem is not None:
                problems += [(p, *problem) for p in where.tolist()]
                value = np.broadcast_to(missing, (m, *missing.shape))
            places.append(where)
            values.append(value)
            oks.append(np.full(m, problem is None))
            stamped = src.path.stamped and group.stamps is not None
            stamps.append(group.stamps if stamped else np.full(m, np.nan))
        latest = former.latest.get(src.name)
        shapes = {v.shape[1:] for v in values} | ({latest.value.shape} if latest else set())
        if len(shapes) > 1:
            raise _Unfit(f"{src.name} comes in shapes {sorted(shapes)}")
        shape = shapes.pop() if shapes else missing.shape
        first = latest.value if latest else np.full(shape, np.nan)  # (row 0: none, unread)
        if not values:
            values = [np.zeros((0, *shape))]
        place = np.concatenate(places) if places else np.zeros(0, dtype=np.int64)
        order = np.argsort(place, kind="stable")
        return _Column(
            place[order],
            np.concatenate([first[None], np.concatenate(values)[order]]),
            np.concatenate([[bool(latest and latest.ok)], *oks])[np.r_[0, order + 1]],
            np.concatenate(
                [[np.nan if latest is None or latest.stamp is None else latest.stamp], *stamps]
            )[np.r_[0, order + 1]],
            np.concatenate([[latest.received if latest else np.nan], received[place[order]]]),
            latest is not None,
            bool(latest and latest.fresh),
            missing,
            sorted(problems),
        )

    # ------------------------------------------------------------------------------ forming
    def form(self, chunk: Chunk) -> list[tuple[int, P.StateSample]] | None:
        """The chunk's samples, each with the place of the message it formed at (a tick's:
        the message it comes before), the former moved on; None: nothing changed, take the
        messages one by one."""
        try:
            return self._form(chunk)
        except _Unfit:
            return None

    def _form(self, chunk: Chunk) -> list[tuple[int, P.StateSample]]:
        former, tmap = self.former, self.tmap
        if former.pending is not None:
            raise _Unfit("a sample waits")
        received = chunk.log_ns.astype(np.float64) * 1e-9
        columns = {s.name: self._column(s, chunk.topics.get(s.topic, []), received)
                   for s in self.sources}  # fmt: skip
        # the samples: at each trigger message (after taking it), or at each tick (before
        # the message it comes before)
        if tmap.trigger is not None:
            parts = chunk.topics.get(tmap.trigger, [])
            where = np.concatenate([w for w, _ in parts]) if parts else np.zeros(0, np.int64)
            order = np.argsort(where, kind="stable")
            formed_at = where[order]
            sees = formed_at + 1
            r = received[formed_at]
            stamps = [g.stamps for _, g in parts]
            if tmap.stamp == "header" and parts and all(s is not None for s in stamps):
                t_raw = np.concatenate(stamps)[order]
            else:
                t_raw = r
        else:
            ticks = chunk.ticks if chunk.ticks is not None else np.zeros(0, np.int64)
            formed_at = sees = chunk.tick_places
            r = t_raw = ticks.astype(np.float64) * 1e-9
        k_all = len(sees)
        # each source's latest row for every sample (0: the one before the chunk)
        idx = {n: np.searchsorted(c.places, sees, side="left") for n, c in columns.items()}
        has = {n: (i > 0) | columns[n].had for n, i in idx.items()}
        if tmap.sync:
            before = np.r_[-1, sees[:-1]]  # fresh: received since the sample before
            for name in self.synced:
                c, i = columns[name], idx[name]
                fresh = np.zeros(k_all, dtype=bool)
                if len(c.places):
                    fresh = (i > 0) & (c.places[np.maximum(i - 1, 0)] >= before)
                if k_all and i[0] == 0:
                    fresh[0] = c.fresh0
                late = np.abs(c.stamps[i] - t_raw) > STAMP_TOLERANCE
                if not (has[name] & fresh & ~late).all():
                    raise _Unfit("a synchronised sample is not complete at its trigger")
        notes: list[tuple[str, str, str, int]] = []
        rows: dict[str, np.ndarray] = {}  # each sample's row; -1: none yet, -2: missing data
        for src in self.sources:
            c, i, got = columns[src.name], idx[src.name], has[src.name]
            if src is not self.action and not got.all():
                notes.append((src.name, NO_MESSAGE, f"no message on {src.topic} yet",
                              int((~got).sum())))  # fmt: skip
            row = np.where(got, i, -1)
            if src.max_age is not None:
                safe = np.where(got, i, 0)
                header_clock = tmap.stamp == "header" and src.path.stamped
                age = (t_raw - c.stamps[safe]) if header_clock else (r - c.received[safe])
                stale = got & c.ok[safe] & (age > src.max_age)
                if stale.any():
                    first = float(age[np.argmax(stale)])
                    notes.append((src.name, STALE,
                                  f"the latest message on {src.topic} is {first:.3f} s old "
                                  f"(max_age {src.max_age} s)", int(stale.sum())))  # fmt: skip
                    row = np.where(stale, -2, row)
            if src is not self.action:
                row = np.where(row == -1, -2, row)  # a field without a message: missing data
            rows[src.name] = row
        t = np.where(np.isfinite(t_raw), t_raw, r)
        # ------------------------------------------------------------------ commit
        for src in self.sources:
            first: dict = {}
            for _, code, detail in columns[src.name].problems:
                first.setdefault(code, [detail, 0])[1] += 1
            for code, (detail, count) in first.items():
                former.problems.note(src.name, code, detail, count)
        for name, code, detail, count in notes:
            former.problems.note(name, code, detail, count)
        episode, step, reset = self._episodes(chunk, sees)
        samples = self._samples(columns, rows, episode, step, reset, t)
        self._move_on(columns, sees, samples)
        return list(zip(formed_at.tolist(), samples, strict=True))

    def _episodes(self, chunk: Chunk, sees: np.ndarray):
        """Each sample's episode, step and reset, the episodes topic's messages taken in
        their places (few: a loop over them)."""
        former, ep = self.former, self.tmap.episodes
        k_all = len(sees)
        episode = np.zeros(k_all, dtype=np.int64)
        step = np.zeros(k_all, dtype=np.int64)
        reset = np.zeros(k_all, dtype=bool)
        marks: list[tuple[int, object]] = []
        for where, group in chunk.topics.get(ep.topic, []) if ep.topic else []:
            marks += list(zip(where.tolist(), group.episodes, strict=True))
        marks.sort(key=lambda m: m[0])
        done = 0

        def run_to(stop: int) -> None:
            nonlocal done
            n = stop - done
            if n <= 0:
                return
            episode[done:stop] = former.episode
            step[done:stop] = former.step + np.arange(n)
            reset[done] = former.reset_next
            former.step += n
            former.reset_next = False
            done = stop

        for place, value in marks:
            run_to(int(np.searchsorted(sees, place, side="right")))
            former._episode_message(value)
        run_to(k_all)
        return episode, step, reset

    def _samples(self, columns, rows, episode, step, reset, t) -> list[P.StateSample]:
        former, tmap = self.former, self.tmap
        direct = [(s.name, columns[s.name].values, columns[s.name].missing,
                   rows[s.name].tolist()) for s in former.direct]  # fmt: skip
        derived = former.derived
        previous = dict(former.previous)
        seq0 = former.seq
        if self.action is not None:
            a = columns[self.action.name]
            actions = [None if k == -1 else (a.missing if k == -2 else a.values[k])
                       for k in rows[self.action.name].tolist()]  # fmt: skip
        else:
            actions = [None] * len(t)
        episodes, steps, resets, times = episode.tolist(), step.tolist(), reset.tolist(), t.tolist()
        out = []
        for k in range(len(times)):
            fields = {n: (values[r[k]] if r[k] >= 0 else missing)
                      for n, values, missing, r in direct}  # fmt: skip
            for src in derived:
                if resets[k] or src.previous not in previous:
                    fields[src.name] = fields[src.previous]
                else:
                    fields[src.name] = previous[src.previous]
            for src in derived:
                previous[src.previous] = fields[src.previous]
            out.append(
                P.StateSample(
                    env=tmap.env, episode=episodes[k], step=steps[k], seq=seq0 + k,
                    t=times[k], fields=fields, action=actions[k], reset=resets[k],
                )
            )  # fmt: skip
        former.previous = previous
        return out

    def _move_on(self, columns, sees: np.ndarray, samples: list) -> None:
        """The former's state after the chunk: each source's latest message, and whether it
        came after the chunk's last sample."""
        former = self.former
        last_sample = int(sees[-1]) if len(sees) else None
        for name, c in columns.items():
            m = len(c.places)
            if m:
                fresh = last_sample is None or int(c.places[-1]) >= last_sample
                stamp = None if np.isnan(c.stamps[m]) else float(c.stamps[m])
                former.latest[name] = _Latest(
                    c.values[m], stamp, float(c.received[m]), fresh, bool(c.ok[m])
                )
            elif name in former.latest and last_sample is not None:
                former.latest[name].fresh = False
        former.seq += len(samples)
        former.samples += len(samples)
