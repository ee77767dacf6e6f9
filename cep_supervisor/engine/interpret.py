"""Level II, interpretation: the intervals of the steps and situations (docs/language.md,
"Steps and situations").

An inactive element starts where `start` and `general` are known true and `end` known false;
an active one ends where `general` is known false or `end` known true. A step is interpreted
only while a situation of one of its solutions is active (its gates).
"""

from __future__ import annotations

import numpy as np

from .plan import ElementPlan
from .tick import TickContext

_count = np.count_nonzero


class Interpret:
    def __init__(self, elements: tuple[ElementPlan, ...], kernels):
        def kernel(node, which):
            return None if node is None else kernels.truth(node, which)

        self.elements = [
            (
                el,
                # the kernels an inactive element must pass to start, in order
                tuple(
                    k
                    for k in (kernel(el.start, "T"), kernel(el.general, "T"), kernel(el.end, "F"))
                    if k is not None
                ),
                # the kernels of which one ends an active element
                tuple(k for k in (kernel(el.general, "F"), kernel(el.end, "T")) if k is not None),
            )
            for el in elements
        ]

    def __call__(self, ctx: TickContext, events: list, when: tuple) -> None:
        n, L = ctx.n, ctx.local
        step, t = ctx.step, ctx.t
        for el, start_parts, stop_parts in self.elements:
            slots = el.slots
            active = L[slots.active]
            gate = None
            if el.gates is not None:
                gate = L[el.gates[0]] if el.gates else np.zeros(n, dtype=bool)
                for key in el.gates[1:]:
                    gate = gate | L[key]
            n_active = _count(active)
            act = deact = None
            if n_active < n:
                act = ~active if gate is None else ~active & gate
                for part in start_parts:
                    if not _count(act):  # nothing can start: skip the rest
                        break
                    act = act & part(ctx)
            if n_active:
                stop = None if gate is None else ~gate
                for part in stop_parts:
                    value = part(ctx)
                    stop = value if stop is None else stop | value
                if stop is not None:
                    deact = active & stop
            if act is not None and _count(act):
                L[slots.start] = np.where(act, step, L[slots.start])
                L[slots.start_t] = np.where(act, t, L[slots.start_t])
                events.append(("start", el.kind, el.name, act, when))
                active = active | act
            if deact is not None and _count(deact):
                L[slots.end] = np.where(deact, step, L[slots.end])
                L[slots.end_t] = np.where(deact, t, L[slots.end_t])
                events.append(("end", el.kind, el.name, deact, when))
                active = active & ~deact
            L[slots.active] = active
