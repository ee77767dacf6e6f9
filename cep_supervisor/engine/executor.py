"""The executor contract, and the numpy executor (docs/architecture.md, "Executors").

An executor runs a plan's ticks and owns the per-environment state in the form it runs on;
the `Supervisor` holds one and talks to it through these calls only:

    tick(rows, fields, shapes, step, t, episode, reset) -> Feedback
        one sample per row: `rows` distinct engine rows (int64, below `capacity`); `fields`
        name -> float64 (n, ...) arrays already checked against `shapes` (the field shapes
        fixed so far and those this tick shows first; a field the samples lack may be
        absent); `step` float64, `t` float64 with NaN where a sample has none (or None),
        `episode` int64, `reset` bool (or None). A tick that raises changes no state.
    grow(capacity), compact(keep, capacity), reset(rows)
        room for more rows; keep rows `keep` only, renumbered 0..; forget rows (their next
        sample starts afresh)
    capacity, state_bytes(), columns()
        rows held; memory held; the state as the numpy executor's columns (`state.State`),
        which another executor takes over (the state goes with a change of executor)
    snapshot(rows), restore(columns, capacity)
        copies of the rows' state as the numpy executor's columns (one array or None per
        slot of the layout, row i being rows[i]), changing nothing; the state made anew of
        such columns (rows 0.., the rest fresh, in `capacity` rows): ValueError, before
        anything changes, where they do not fit the layout

An executor that cannot take a model, or a tick's new field shapes, raises `Unsupported`.

The numpy executor is the reference: a fixed sequence of numpy operations over the batch,
whatever the number of environments. Order within a tick: episode boundaries, the
histories, level I (observations), level II (situations, then steps), the trajectory
paths, level III (diagnosis).
"""

from __future__ import annotations

import numpy as np

from . import trajectory as T
from .diagnose import Diagnose
from .feedback import Feedback
from .interpret import Interpret
from .kernels import NumpyKernels
from .observe import Observe
from .plan import Plan
from .state import State
from .tick import TickContext

_count = np.count_nonzero


class Unsupported(Exception):
    """A model (or field shapes) an executor cannot take; the reason says why. Raised before
    the executor changes anything: the Supervisor hands the state to the numpy executor."""


class NumpyExecutor:
    name = "numpy"

    def __init__(self, plan: Plan, capacity: int = 1, state: State | None = None):
        self.plan = plan
        self.state = state if state is not None else State(plan.layout, capacity)
        self.kernels = kernels = NumpyKernels(plan)
        self.observe = Observe(plan, kernels)
        self.situations = Interpret(plan.situations, kernels)
        self.steps = Interpret(plan.steps, kernels)
        self.diagnose = Diagnose(plan, kernels)
        # histories (lag, first) must see every tick, whatever is evaluated lazily later
        self.histories = [kernels.num(h.node) for h in plan.histories]
        self.paths_by_key = {(p.observation, p.step): p for p in plan.paths}
        self.n_cache = kernels.n_cache  # (every kernel is built by now)

    # ------------------------------------------------------------------------ the contract
    @property
    def capacity(self) -> int:
        return self.state.capacity

    def grow(self, capacity: int) -> None:
        self.state.grow(capacity)

    def compact(self, keep: np.ndarray, capacity: int) -> None:
        self.state.compact(keep, capacity)

    def reset(self, rows) -> None:
        self.state.arrays[self.plan.env.seen][rows] = False

    def state_bytes(self) -> int:
        return self.state.nbytes()

    def columns(self) -> State:
        return self.state

    def snapshot(self, rows: np.ndarray) -> list:
        return self.state.rows(rows)

    def restore(self, columns: list, capacity: int) -> None:
        self.state = State.restored(self.plan.layout, columns, capacity)

    def tick(self, rows, fields, shapes, step, t, episode, reset) -> Feedback:
        n, st = len(step), self.state
        # the batch's state rows: None (all of them, in order: no gather and scatter), a
        # slice (an ascending run: contiguous copies), or the indices themselves
        first = int(rows[0]) if n else 0
        if n and rows[-1] - first == n - 1 and (n == 1 or not _count(np.diff(rows) != 1)):
            selection = None if n == st.capacity else slice(first, first + n)
        else:
            selection = rows
        dt = self.plan.model.dt
        t = step * dt if t is None else np.where(np.isnan(t), step * dt, t)
        L = st.gather(selection)
        e = self.plan.env
        fresh = (episode != L[e.episode]) | ~L[e.seen]  # a new episode: close the old one
        if reset is not None:
            fresh |= reset
        ctx = TickContext(
            n=n, rows=selection, state=st, local=L, fields=fields, shapes=shapes, step=step,
            t=t, observers=self.plan.observers, paths=self.paths_by_key, n_cache=self.n_cache,
        )  # fmt: skip
        fb = self._levels(ctx, rows, episode, fresh)
        st.scatter(selection, L)
        return fb

    # ------------------------------------------------------------------------ the levels
    def _levels(self, ctx: TickContext, env, episode, fresh) -> Feedback:
        """One tick over the context's rows; `fresh` marks the rows that start an episode."""
        plan, L = self.plan, ctx.local
        events: list = []
        if _count(fresh):
            self.close_episodes(L, fresh, events)
        e = plan.env
        # the state keeps its own copies: a tick of all rows hands the state its arrays, the
        # caller's and the Feedback's among them, which a later tick of some rows writes into
        L[e.episode] = episode.copy() if ctx.rows is None else episode
        L[e.seen] = np.ones(ctx.n, dtype=bool)
        ctx.first_tick = L[e.ep_tick] == 0
        ctx.any_first_tick = bool(_count(ctx.first_tick))
        ctx.last_step, ctx.last_t = L[e.last_step], L[e.last_t]
        when = (episode, ctx.step, ctx.t)
        for kernel in self.histories:
            kernel(ctx)
        self.observe(ctx, events, when)
        if plan.reads_previous_intervals:  # intervals as of the end of the previous tick
            ctx.previous = list(L)
        self.situations(ctx, events, when)
        self.steps(ctx, events, when)
        self.record_paths(ctx)
        fb = self.diagnose(ctx, env, episode, ctx.step)
        fb._events = events
        L[e.ep_tick] = L[e.ep_tick] + 1
        L[e.last_step] = ctx.step.copy() if ctx.rows is None else ctx.step
        L[e.last_t] = ctx.t.copy() if ctx.rows is None else ctx.t
        return fb

    def close_episodes(self, L: list, fresh: np.ndarray, events: list) -> None:
        """Episode boundary: `end` for every open interval and observation, then a clean slate."""
        plan = self.plan
        e = plan.env
        old = (L[e.episode], L[e.last_step] + 1.0, L[e.last_t])
        was_seen = fresh & L[e.seen]
        for el in (*plan.steps, *plan.situations):
            events.append(("end", el.kind, el.name, was_seen & L[el.slots.active], old))
        for o in plan.observations:
            events.append(("end", "observation", o.name, was_seen & L[o.exists], old))
        rows = np.flatnonzero(fresh)
        for slot, spec in enumerate(plan.layout.specs):
            if slot in (e.episode, e.seen) or L[slot] is None:
                continue
            if spec.owned:  # engine-owned, never shared: reset in place
                L[slot][rows] = spec.fill
            else:  # may be shared with a Feedback or the caller: copy, then reset
                arr = L[slot] = L[slot].copy()
                arr[rows] = spec.fill

    def record_paths(self, ctx: TickContext) -> None:
        """Append this tick's point to the path of every FUZZY observation during its step;
        a step interval that started this tick starts a new path."""
        L = ctx.local
        for path in self.plan.paths:
            active = L[path.interval.active]
            if not _count(active):
                continue
            stats = {stat: L[slot] for stat, slot in path.stats}
            restart = active & (L[path.interval.start] == ctx.step)  # began this tick
            stats = T.add_points(stats, ctx.field(path.field), active, restart)
            for stat, slot in path.stats:
                L[slot] = stats[stat]
