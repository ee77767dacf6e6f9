"""The compiled executor's generator, level III (as the numpy executor's `diagnose.py`): each
solution's conditions (their rewards and penalties, consolidated), the shaping of the
potentials, and the corrections."""

from __future__ import annotations

from contextlib import nullcontext as _here

from ..executor import Unsupported
from ..plan import TERM_FAILURE, TERM_SUCCESS


class Diagnose:
    def _diagnose(self) -> None:
        plan, col = self.plan, self.packed.col
        graded = plan.graded
        self.emit("acc = 0")
        self.emit("best = 0.0")
        self.emit("best_abs = -1.0")
        self.emit("success = False")
        self.emit("failure = False")
        hinted = {}
        k_out = 0
        for sol in plan.solutions:
            for corr in sol.corrections:
                hinted[corr.count] = self.assign("False", "hinted")
            with self.block(f"if {col(sol.situation)} or {col(sol.both)}:"):
                prev = self.assign(col(sol.both), "prev_both")
                both = self.assign(f"{col(sol.situation)} and {col(sol.step)}", "both")
                self.emit(f"{col(sol.both)} = {both}")
                evaluated = self.assign(f"{both} or {prev}", "evaluated")
                opened = self.assign(f"{both} and not {prev}", "opened")
                for o in sol.outputs:
                    self._output(o, k_out, evaluated, opened, graded)
                    k_out += 1
                for corr in sol.corrections:
                    count = self.assign("0", "count")
                    with self.block(f"if {both}:"):
                        t, _ = self.truth(corr.when, need_f=False)
                        with self.block(f"if {t}:"):
                            self.emit(f"{count} = {col(corr.count)} + 1")
                    self.emit(f"{col(corr.count)} = {count}")
                    self.emit(f"{hinted[corr.count]} = {count} >= {corr.for_ticks}")
        if graded:
            self.emit("of[i, 0] = best + 0.0")
            self.emit("ob[i, 0] = best_abs >= 0.0")
        else:
            values = ", ".join(repr(float(v)) for v in plan.values_by_rank)
            self.emit(f"of[i, 0] = ({values},)[acc]")
            self.emit("ob[i, 0] = acc > 0")
        self.emit(f"oi[i, 0] = {TERM_FAILURE} if failure else ({TERM_SUCCESS} if success else 0)")
        if plan.shaping:
            self._shaping()
        # corrections: the one listed last written first, so that the first listed wins
        for _, corr in reversed(plan.corrections_by_priority()):
            magnitude = dict(corr.magnitude)
            with self.block(f"if {hinted[corr.count]}:"):
                for comp, h in corr.hint:
                    self.emit(f"oi[i, {1 + comp}] = {h}")
                    mag = magnitude.get(comp)
                    value = "0.0" if mag is None else repr(h * mag + 0.0)
                    self.emit(f"of[i, {1 + comp}] = {value}")
                    self.emit(f"ob[i, {1 + comp}] = {mag is not None}")

    def _shaping(self) -> None:
        """The sum over the potentials of `gamma * Phi(now) - Phi(previous)` (as the numpy
        executor's `Diagnose.shaping`), added to the reward."""
        col, out = self.packed.col, self.out
        total = self.assign("0.0", "shaping")
        for sh in self.plan.shaping:
            now = self.assign("0.0", "phi")
            with self.block(f"if {col(sh.active)}:") if sh.active is not None else _here():
                v = self.num(sh.potential)
                if v.shape != ():
                    raise Unsupported(f"the potential of {sh.name or 'the model'} is not a scalar")
                self.emit(f"{now} = {v.at()}")
            with self.block("if failure or success:"):
                self.emit(f"{now} = 0.0")
            previous = self.assign(col(sh.previous), "prev")
            with self.block(f"if isfin({now}):"):
                with self.block(f"if isfin({previous}):"):
                    self.emit(f"{total} = {total} + ({float(sh.gamma)!r} * {now} - {previous})")
                self.emit(f"{col(sh.previous)} = {now}")
        self.emit(f"of[i, {out.f_shaping}] = {total} + 0.0")
        self.emit(f"of[i, 0] = of[i, 0] + of[i, {out.f_shaping}]")
        self.emit(f"ob[i, 0] = ob[i, 0] or of[i, {out.f_shaping}] != 0.0")

    def _output(self, o, k: int, evaluated: str, opened: str, graded: bool) -> None:
        out, col = self.out, self.packed.col
        mask = self.assign("False", "fires")
        with self.block(f"if {evaluated}:"):
            t, f = self.truth(o.constraint, need_t=o.satisfied, need_f=not o.satisfied)
            self.emit(f"{mask} = {t if o.satisfied else f}")
            value = repr(float(o.value)) if o.rank else None
            if o.rank == 0:
                with self.block(f"if {mask}:"):
                    v = self.num(o.value)
                    if v.shape != ():
                        raise Unsupported(f"the value of {o.condition!r} is not a scalar")
                    value_var = self.assign(v.at(), "value")
                    self.emit(f"{mask} = isfin({value_var})")
                    self.emit(f"of[i, {out.f_graded(k)}] = {value_var}")
                value = f"of[i, {out.f_graded(k)}]"
        if o.once is not None:
            done = self.assign(f"{col(o.once)} and not {opened}", "given")
            self.emit(f"{mask} = {mask} and not {done}")
            self.emit(f"{col(o.once)} = {done} or {mask}")
        with self.block(f"if {mask}:"):
            self.emit(f"ob[i, {out.b_fired + k}] = True")
            if graded:
                self.emit(f"size = abs({value})")
                with self.block(f"if size > best_abs or (size == best_abs and {value} < best):"):
                    self.emit(f"best = {value}")
                    self.emit("best_abs = size")
            else:
                self.emit(f"acc = max(acc, {o.rank})")
            if o.terminate == TERM_FAILURE:
                self.emit("failure = True")
            elif o.terminate == TERM_SUCCESS:
                self.emit("success = True")
