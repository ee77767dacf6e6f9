"""The compiled executor's generator, level II (as the numpy executor's `interpret.py`):
each situation's and step's interval, started and ended by its constraints."""

from __future__ import annotations


class Interpret:
    def _interpret(self, el, ev: dict) -> None:
        col = self.packed.col
        slots = el.slots
        active = self.assign(col(slots.active), "active")
        gate = None
        if el.gates is not None:
            gate = " or ".join(col(g) for g in el.gates) or "False"
            gate = self.assign(gate, "gate")
        act, deact = self.assign("False", "act"), self.assign("False", "deact")
        can_start = f"not {active}" + (f" and {gate}" if gate else "")
        with self.block(f"if {can_start}:"):
            parts = []
            for node, side in ((el.start, "T"), (el.general, "T"), (el.end, "F")):
                if node is not None:
                    parts.append((node, side))
            self._all_of(act, parts)
        with self.block(f"if {active}:"):
            stops = [f"not {gate}"] if gate else []
            if stops:
                self.emit(f"{deact} = {stops[0]}")
            for node, side in ((el.general, "F"), (el.end, "T")):
                if node is None:
                    continue
                with self.block(f"if not {deact}:"):
                    t, f = self.truth(node, need_t=side == "T", need_f=side == "F")
                    self.emit(f"{deact} = {t if side == 'T' else f}")
        with self.block(f"if {act}:"):
            self.emit(f"{col(slots.start)} = st")
            self.emit(f"{col(slots.start_t)} = tt")
            self.emit(f"ob[i, {ev[('start', el.kind, el.name, False)]}] = True")
            self.emit(f"{col(slots.active)} = True")
        with self.block(f"if {deact}:"):
            self.emit(f"{col(slots.end)} = st")
            self.emit(f"{col(slots.end_t)} = tt")
            self.emit(f"ob[i, {ev[('end', el.kind, el.name, False)]}] = True")
            self.emit(f"{col(slots.active)} = False")

    def _all_of(self, target: str, parts: list) -> None:
        """target = every part holds (known true, or known false for side "F"), evaluated in
        order and no further than the first that does not."""
        if not parts:
            self.emit(f"{target} = True")
            return
        (node, side), rest = parts[0], parts[1:]
        t, f = self.truth(node, need_t=side == "T", need_f=side == "F")
        holds = t if side == "T" else f
        if not rest:
            self.emit(f"{target} = {holds}")
            return
        with self.block(f"if {holds}:"):
            self._all_of(target, rest)
