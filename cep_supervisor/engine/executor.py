"""The numpy executor: runs a plan tick by tick as a fixed sequence of numpy operations over
the batch, whatever the number of environments (docs/architecture.md).

Order within a tick: episode boundaries, the histories, level I (observations), level II
(situations, then steps), the trajectory paths, level III (diagnosis).
"""

from __future__ import annotations

import numpy as np

from . import trajectory as T
from .diagnose import Diagnose
from .feedback import Feedback
from .interpret import Interpret
from .kernels import NumpyKernels
from .kernels import count_nonzero as _count
from .observe import Observe
from .plan import Plan
from .tick import TickContext


class NumpyExecutor:
    name = "numpy"

    def __init__(self, plan: Plan):
        self.plan = plan
        self.kernels = kernels = NumpyKernels(plan)
        self.observe = Observe(plan, kernels)
        self.situations = Interpret(plan.situations, kernels)
        self.steps = Interpret(plan.steps, kernels)
        self.diagnose = Diagnose(plan, kernels)
        # histories (lag, first) must see every tick, whatever is evaluated lazily later
        self.histories = [kernels.num(h.node) for h in plan.histories]
        self.paths_by_key = {(p.observation, p.step): p for p in plan.paths}
        self.n_cache = kernels.n_cache  # (every kernel is built by now)

    def context(self, **inputs) -> TickContext:
        return TickContext(
            observers=self.plan.observers, paths=self.paths_by_key, n_cache=self.n_cache, **inputs
        )

    def tick(self, ctx: TickContext, env, episode, fresh) -> Feedback:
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
