"""Level III, diagnosis: each solution's conditions, consolidated into one evaluative value per
environment, and its corrections (docs/language.md, "Conditions", "Corrections").

A condition is evaluated while its solution's situation and step are both active, and once
more on the tick on which either ends; its reward fires where its constraint is known true, its
penalty where known false (a graded one only where its value is known: NaN does not fire,
and an infinite one, an overflow, is the sample's evaluation error). Of the
values that fired, the one of largest magnitude wins (a tie between +x and -x: -x): for a model
of numbers only, through each number's rank, else value by value. A correction counts the
consecutive active ticks on which its `when` held, and hints from its `for`-th on; the solution
listed first wins a component. Shaping adds, per potential, `gamma * Phi(now) - Phi(previous
tick)` to the consolidated value (docs/language.md, "Shaping").
"""

from __future__ import annotations

import numpy as np

from .feedback import Feedback
from .kernels import EvaluationError
from .plan import TERM_FAILURE, TERM_SUCCESS, Plan
from .tick import TickContext


def overflow(solution: str, condition: str, value: float) -> EvaluationError:
    """A graded value that came out infinite where its condition fired: it overflowed, and
    the sample is an evaluation_error rather than silently unrewarded (NaN, unknown, is not)."""
    return EvaluationError(
        f"the graded value of condition {condition!r} ({solution}) overflows to {value}"
    )


_count = np.count_nonzero


class Diagnose:
    def __init__(self, plan: Plan, kernels):
        self.plan = plan
        self.n_actions = plan.n_actions
        self.values_by_rank = plan.values_by_rank
        self.solutions = [
            (
                sol,
                [
                    (
                        out,
                        kernels.truth(out.constraint, "T" if out.satisfied else "F"),
                        kernels.num(out.value) if out.rank == 0 else None,
                    )
                    for out in sol.outputs
                ],
                [(corr, kernels.truth(corr.when, "T")) for corr in sol.corrections],
            )
            for sol in plan.solutions
        ]
        # corrections in priority order, reversed so that the first listed is written last
        self.by_priority = [
            (corr.count, [(comp, h, dict(corr.magnitude).get(comp)) for comp, h in corr.hint])
            for _, corr in reversed(plan.corrections_by_priority())
        ]
        self.intervals = [(el.kind, el.name, el.slots.active) for el in plan.elements]
        self.potentials = [(sh, kernels.num(sh.potential)) for sh in plan.shaping]

    def __call__(self, ctx: TickContext, env, episode, step) -> Feedback:
        n, L = ctx.n, ctx.local
        graded = self.plan.graded
        acc = np.zeros(n, dtype=np.int64)  # numbers only: the rank of the winning value
        if graded:
            best = np.zeros(n)  # else the winning value itself, and its magnitude
            best_abs = np.full(n, -1.0)
        failure = success = None
        fired = []
        hinted = {}
        for sol, outputs, corrections in self.solutions:
            situation, prev = L[sol.situation], L[sol.both]
            if not _count(situation) and not _count(prev):
                # all False: nothing to evaluate, nothing closing (a new array: state arrays
                # are never shared between slots, since a batch of some rows writes in place)
                L[sol.both] = np.zeros(n, dtype=bool)
                continue
            both = situation & L[sol.step]
            L[sol.both] = both
            evaluated = both | prev  # active, or closing on this tick
            opened = both & ~prev
            for out, kernel, value_of in outputs:
                mask = evaluated & kernel(ctx)
                value = out.value
                if value_of is not None and _count(mask):  # graded: fires where finite
                    value = np.broadcast_to(np.asarray(value_of(ctx), dtype=np.float64), (n,))
                    if _count(mask & np.isinf(value)):
                        raise overflow(sol.name, out.condition, value[mask & np.isinf(value)][0])
                    mask = mask & np.isfinite(value)
                if out.once is not None:
                    done = L[out.once] & ~opened
                    mask = mask & ~done
                    L[out.once] = done | mask
                if not _count(mask):
                    continue
                fired.append((sol.name, out.condition, value, mask))
                if graded:  # the largest |v| wins, -x over +x
                    size = np.abs(value)
                    wins = mask & ((size > best_abs) | ((size == best_abs) & (value < best)))
                    best = np.where(wins, value, best)
                    best_abs = np.where(wins, size, best_abs)
                else:
                    acc = np.maximum(acc, mask * out.rank)
                if out.terminate == TERM_FAILURE:
                    failure = mask if failure is None else failure | mask
                elif out.terminate == TERM_SUCCESS:
                    success = mask if success is None else success | mask
            for corr, when in corrections:
                count = (L[corr.count] + 1) * (both & when(ctx))
                L[corr.count] = count
                mask = count >= corr.for_ticks
                if _count(mask):
                    hinted[corr.count] = mask
        terminate = np.zeros(n, dtype=np.int8)
        if success is not None:
            terminate[success] = TERM_SUCCESS
        if failure is not None:
            terminate[failure] = TERM_FAILURE
        hint = np.zeros((n, self.n_actions), dtype=np.int8)
        correction = np.zeros((n, self.n_actions), dtype=np.float64)
        corrected = np.zeros((n, self.n_actions), dtype=bool)
        for count, components in self.by_priority:
            mask = hinted.get(count)
            if mask is None:
                continue
            for comp, h, mag in components:
                hint[mask, comp] = h
                correction[mask, comp] = 0.0 if mag is None else h * mag + 0.0  # (not -0.0)
                corrected[mask, comp] = mag is not None
        # a batch of all rows works on the state's own arrays, which a later batch of some
        # rows writes into in place: the Feedback keeps copies of the intervals it reports
        if ctx.rows is None:
            active = {slot: L[slot].copy() for *_, slot in self.intervals}
        else:
            active = L
        if graded:
            reward, has_reward = best + 0.0, best_abs >= 0  # (+ 0.0: no -0.0)
        else:
            reward, has_reward = self.values_by_rank[acc], acc > 0
        shaping = None
        if self.potentials:
            shaping = self.shaping(ctx, terminate != 0)
            reward, has_reward = reward + shaping, has_reward | (shaping != 0)
        return Feedback(
            env=env,
            episode=episode,
            step=step,
            reward=reward,
            has_reward=has_reward,
            terminate=terminate,
            hint=hint,
            correction=correction,
            corrected=corrected,
            fired=fired,
            active=(self.intervals, active),
            events=[],
            shaping=shaping,
        )

    def shaping(self, ctx: TickContext, ends: np.ndarray) -> np.ndarray:
        """Per row, the sum over the potentials of `gamma * Phi(now) - Phi(previous)`: Phi(now)
        0 outside its solution and where the episode ends; a missing one (or none before, at
        an episode's first tick) adds nothing, and a missing one keeps the previous."""
        n, L = ctx.n, ctx.local
        total = np.zeros(n)
        for sh, potential in self.potentials:
            now = np.broadcast_to(np.asarray(potential(ctx), dtype=np.float64), (n,))
            if sh.active is not None:
                now = np.where(L[sh.active], now, 0.0)
            now = np.where(ends, 0.0, now)
            previous, known = L[sh.previous], np.isfinite(now)
            total = total + np.where(known & np.isfinite(previous), sh.gamma * now - previous, 0.0)
            L[sh.previous] = np.where(known, now, previous)
        return total + 0.0  # (no -0.0)
