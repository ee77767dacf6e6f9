"""The compiled executor's generator, level I (as the numpy executor's `observe.py`): the
histories (`lag`, `first`) at the start of a row, and each observation's presence and
life-cycle events."""

from __future__ import annotations

import numpy as np

from ...lang import ir
from .emit import Value, _ident


class Observe:
    def histories(self) -> None:
        """Every lag and first, at the start of the row, after the episode boundary."""
        for h in self.plan.histories:
            x = self._materialise(self.num(h.node.children[0]))
            _, start, _ = self.packed.columns[h.slot]
            shape = x.shape
            size = int(np.prod(shape))
            indices = list(x.indices()) if shape else [()]
            if isinstance(h.node, ir.First):
                names = []
                for k, index in enumerate(indices):
                    col = f"F[r, {start + k}]"
                    with self.block("if first_tick:"):
                        self.emit(f"{col} = {x.at(index)}")
                    names.append(self.assign(col))
            else:  # a shift register of k entries: the oldest out, x in
                names = [self.assign(f"F[r, {start + k}]") for k in range(size)]
                for j in range(h.node.k - 1):
                    for k in range(size):
                        self.emit(
                            f"F[r, {start + j * size + k}] = F[r, {start + (j + 1) * size + k}]"
                        )
                for k, index in enumerate(indices):
                    self.emit(f"F[r, {start + (h.node.k - 1) * size + k}] = {x.at(index)}")
            order = {index: k for k, index in enumerate(indices)}
            value = Value(shape, lambda index, n=names, o=order: n[o[tuple(index)]])
            self._remember(("num", id(h.node)), value)

    def _observe(self, ev: dict) -> None:
        col = self.packed.col
        for o in self.plan.observations:
            present = self._present(o.name)
            exists = self.assign(col(o.exists), "exists")
            if o.present is None:
                self.emit(f"{present} = True")
                self.emit(f"ob[i, {ev[('new', 'observation', o.name, False)]}] = not {exists}")
                self.emit(f"ob[i, {ev[('update', 'observation', o.name, False)]}] = {exists}")
                self.emit(f"{col(o.exists)} = True")
                self.emit(f"{col(o.just_new)} = not {exists}")
                continue
            p, _ = self.truth(o.present, need_f=False)
            self.emit(f"{present} = {p}")
            self.emit(f"unknown_{_ident(o.name)} = 0.0")  # (see _prop)
            with self.block(f"if not {present}:"):
                self.emit(f"unknown_{_ident(o.name)} = NAN")
            pend = self.assign(col(o.pend), "pend")
            just_new = self.assign(col(o.just_new), "just_new")
            new = self.assign(f"{present} and not {exists}", "new")
            miss = self.assign(f"{exists} and not {present}", "miss")
            cancel = self.assign(f"{miss} and {just_new}", "cancel")
            ended = self.assign(f"{miss} and not {just_new} and {pend} >= {o.pending}", "ended")
            was_pending = f"({pend} > 0)"
            events = {
                "new": new,
                "update": f"{present} and {exists} and not {was_pending}",
                "continue": f"{present} and {was_pending}",
                "pending": f"{miss} and not {just_new} and not {was_pending} and not {ended}",
                "cancel": cancel,
                "end": ended,
            }
            for kind, expr in events.items():
                self.emit(f"ob[i, {ev[(kind, 'observation', o.name, False)]}] = {expr}")
            self.emit(
                f"{col(o.pend)} = ({pend} + 1) if ({miss} and not {cancel} and not {ended}) else 0"
            )
            self.emit(f"{col(o.exists)} = ({exists} and not {cancel} and not {ended}) or {new}")
            self.emit(f"{col(o.just_new)} = {new}")
