"""Level I, observation: each observation's presence, its pending limit and its life-cycle
events (docs/language.md, "Observations")."""

from __future__ import annotations

import numpy as np

from .plan import ObservationPlan, Plan
from .tick import TickContext

_count = np.count_nonzero

NAN = np.nan


class Observe:
    def __init__(self, plan: Plan, kernels):
        self.observations: list[tuple[ObservationPlan, object]] = [
            (o, None if o.present is None else kernels.truth(o.present, "T"))
            for o in plan.observations
        ]

    def __call__(self, ctx: TickContext, events: list, when: tuple) -> None:
        n, L = ctx.n, ctx.local
        for o, present in self.observations:
            exists = L[o.exists]
            if present is None:  # present in every sample
                new = ~exists
                events.append(("new", "observation", o.name, new, when))
                events.append(("update", "observation", o.name, exists, when))
                L[o.exists] = np.ones(n, dtype=bool)
                L[o.just_new] = new.copy()  # the event keeps `new`: the state must not share it
                continue
            p = present(ctx)
            pend = L[o.pend]
            n_present = _count(p)
            if n_present == n and _count(exists) == n and not _count(pend):
                # the steady state: tracked before, tracked now
                events.append(("update", "observation", o.name, p, when))
                L[o.just_new] = ~p
                continue
            just_new = L[o.just_new]
            new = p & ~exists
            miss = exists & ~p
            was_pending = pend > 0
            cancel = miss & just_new
            ended = miss & ~just_new & (pend >= o.pending)
            going_pending = miss & ~just_new & ~was_pending & ~ended
            events.append(("new", "observation", o.name, new, when))
            events.append(("update", "observation", o.name, p & exists & ~was_pending, when))
            events.append(("continue", "observation", o.name, p & was_pending, when))
            events.append(("pending", "observation", o.name, going_pending, when))
            events.append(("cancel", "observation", o.name, cancel, when))
            events.append(("end", "observation", o.name, ended, when))
            L[o.pend] = (pend + 1) * (miss & ~cancel & ~ended)
            L[o.exists] = (exists & ~cancel & ~ended) | new
            L[o.just_new] = new.copy()  # (as above)
            if n_present != n:
                ctx.unknown[o.name] = np.where(p, 0.0, NAN)
