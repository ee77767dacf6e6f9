"""Generate, from a plan, one Python function that numba compiles: a whole tick (episode
boundaries, histories, the three levels, the paths, consolidation, corrections and events)
as one loop over the batch's rows, each row's values as scalars (docs/architecture.md).

The generator's rooms mirror the numpy executor: `emit.py` (the lines and variables),
`expressions.py` (each IR node, as `kernels.py`), `observe.py`, `interpret.py` and
`diagnose.py` (the three levels); this module lays out the packed state and the outputs and
writes the tick in their order. The generated tick works in place on the packed state
(`PackedLayout`: one float64, one int64 and one bool matrix, a column range per slot of the
plan's layout) and writes its answers into three output matrices whose columns `Outputs`
names. The semantics are the numpy executor's, which the tests hold it to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...lang import ir
from .. import trajectory as T
from ..executor import Unsupported
from ..plan import Plan
from .diagnose import Diagnose
from .emit import Emission, _ident, _literal
from .expressions import Expressions, _nodes, _reachable, _references
from .interpret import Interpret
from .observe import Observe

CODEGEN_VERSION = 1  # part of the cache key: a change to the generated code changes it

__all__ = ["CODEGEN_VERSION", "Generator", "Outputs", "PackedLayout", "Unsupported"]


# ------------------------------------------------------------------------------------- layout
@dataclass
class PackedLayout:
    """Where each state slot lives in the packed matrices: (matrix, first column, shape)."""

    columns: dict[int, tuple[str, int, tuple]] = field(default_factory=dict)
    widths: dict[str, int] = field(default_factory=lambda: {"F": 0, "I": 0, "B": 0})

    def add(self, slot: int, dtype, shape: tuple) -> None:
        matrix = {np.float64: "F", np.int64: "I", bool: "B"}[dtype]
        self.columns[slot] = (matrix, self.widths[matrix], shape)
        self.widths[matrix] += int(np.prod(shape, dtype=np.int64))

    def col(self, slot: int, k: int = 0) -> str:
        matrix, start, _ = self.columns[slot]
        return f"{matrix}[r, {start + k}]"


@dataclass
class Outputs:
    """The columns of the three output matrices (n rows each)."""

    n_actions: int
    graded: list[int]  # output index of each graded value column
    n_outputs: int
    events: list[tuple[str, str, str, bool]]  # (kind, element, name, of the closed episode)
    intervals: list[tuple[str, str]]  # (kind, name) of each active column
    shaping: bool = False  # the model has potentials: a column for the shaping

    # float64: reward, correction per action, a graded value per graded output, the closed
    # episode's number, end step and time (for the events of an episode boundary), and the
    # shaping where the model has potentials
    @property
    def f_width(self) -> int:
        return 1 + self.n_actions + len(self.graded) + 3 + self.shaping

    @property
    def f_shaping(self) -> int:
        return self.f_closed + 3

    def f_graded(self, k: int) -> int:
        return 1 + self.n_actions + self.graded.index(k)

    @property
    def f_closed(self) -> int:
        return 1 + self.n_actions + len(self.graded)

    # int8: terminate, hint per action
    @property
    def i_width(self) -> int:
        return 1 + self.n_actions

    # bool: has_reward, corrected per action, fired per output, each event, each interval
    @property
    def b_fired(self) -> int:
        return 1 + self.n_actions

    @property
    def b_events(self) -> int:
        return self.b_fired + self.n_outputs

    @property
    def b_active(self) -> int:
        return self.b_events + len(self.events)

    @property
    def b_width(self) -> int:
        return self.b_active + len(self.intervals)


# ---------------------------------------------------------------------------------- generator
class Generator(Emission, Expressions, Observe, Interpret, Diagnose):
    """Writes the tick of one plan for the given field shapes (None: a field never seen)."""

    def __init__(self, plan: Plan, field_shapes: dict[str, tuple | None]):
        self.plan = plan
        self.field_shapes = field_shapes
        if plan.observers:
            raise Unsupported(
                f"observation {sorted(plan.observers)[0]!r} has a Python observer, which "
                "compiled code cannot call"
            )
        self.lines: list[str] = []
        self.indent = 2
        self.n_vars = 0
        self.scopes: list[dict] = [{}]
        self.guarded: dict[tuple, str] = {}  # nodes computed once a row, behind a flag
        self.refs = _references(plan)
        self.fields = sorted(  # the fields the tick reads, of a known shape: its arguments
            {n.name for n in _nodes(plan) if isinstance(n, ir.Field)}
            | {p.field for p in plan.paths}
        )
        self.fields = [n for n in self.fields if field_shapes.get(n) is not None]
        self.intervals = {(el.kind, el.name): el.slots for el in plan.elements}
        self.paths = {(p.observation, p.step): p for p in plan.paths}
        self.always_present = {o.name: o.present is None for o in plan.observations}
        self.packed = self._packed_layout()
        self.previous: dict = {}  # (kind, name, attr) -> the local holding its previous value
        self.row_init: list[str] = []  # what every row starts with (the guards' flags)
        graded = [
            k
            for k, out in enumerate(o for sol in plan.solutions for o in sol.outputs)
            if out.rank == 0
        ]
        self.out = Outputs(
            plan.n_actions,
            graded,
            sum(len(sol.outputs) for sol in plan.solutions),
            self._event_table(),
            [(el.kind, el.name) for el in plan.elements],
            bool(plan.shaping),
        )
        self._expression_tables()

    def _packed_layout(self) -> PackedLayout:
        packed = PackedLayout()
        shapes = {h.slot: self._history_shape(h.node) for h in self.plan.histories}
        for slot, spec in enumerate(self.plan.layout.specs):
            shape = spec.shape if spec.shape is not None else shapes[slot]
            packed.add(slot, spec.dtype, shape)
        offsets = list(T.STAT_OFFSETS.values())
        for path in self.plan.paths:  # the runtime reads a path's sums as one column range
            starts = [packed.columns[slot][1] for _, slot in path.stats]
            if starts != [starts[0] + k for k in offsets]:  # (as `runtime.py` reads them)
                raise Unsupported("a path's running sums are not one column range")
        return packed

    def _history_shape(self, node) -> tuple:
        shape = self.shape(node.children[0])
        return ((node.k,) + shape) if isinstance(node, ir.Lag) else shape

    def _event_table(self) -> list[tuple[str, str, str, bool]]:
        """The events a tick can make, in the order the numpy executor makes them."""
        plan = self.plan
        table = [("end", el.kind, el.name, True) for el in (*plan.steps, *plan.situations)]
        table += [("end", "observation", o.name, True) for o in plan.observations]
        for o in plan.observations:
            kinds = ("new", "update") if o.present is None else (
                "new", "update", "continue", "pending", "cancel", "end"
            )  # fmt: skip
            table += [(kind, "observation", o.name, False) for kind in kinds]
        for el in plan.elements:
            table += [("start", el.kind, el.name, False), ("end", el.kind, el.name, False)]
        return table

    def generate(self) -> str:
        """The source of the module with the tick function."""
        body = self._body()
        args = ["rows", "F", "I", "B", *(f"f_{_ident(n)}" for n in self.fields)]
        args += ["step", "t", "episode", "reset", "of", "oi", "ob"]
        # a tick that fits paths allocates their scratch once (runtime.PATH_SCRATCH)
        fits = any(key[0] == "path" for key in self.guarded)
        scratch = ["    work = np.empty(PATH_SCRATCH)"] if fits else []
        head = [
            '"""Generated by cep_supervisor.engine.compiled.codegen: do not edit."""',
            "import math",
            "import numpy as np",
            "from numba import njit",
            "from cep_supervisor.engine.compiled.runtime import (",
            "    NAN, INF, fin, isfin, minimum, maximum, divide, sqrt_, clip,",
            "    add_point, path_features, membership, PATH_SCRATCH,",
            ")",
            "",
            "",
            '@njit(cache=True, nogil=True, error_model="numpy")',
            f"def tick({', '.join(args)}):",
            *scratch,
            "    for i in range(rows.shape[0]):",
            "        r = rows[i]",
            "        st = step[i]",
            "        tt = t[i] if t.shape[0] else NAN",
            "        if tt != tt:  # no timestamp: step x dt",
            f"            tt = st * {float(self.plan.model.dt)!r}",
            "        ep = episode[i]",
        ]
        init = ["        " + line for line in self.row_init]
        return "\n".join(head + init + body) + "\n"

    def _body(self) -> list[str]:
        plan, packed, out = self.plan, self.packed, self.out
        col = packed.col
        e = plan.env
        ev = {key: out.b_events + k for k, key in enumerate(out.events)}
        # -- the episode boundary: the old episode's intervals and observations end
        self.emit(f"fresh = reset[i] or not {col(e.seen)} or ep != {col(e.episode)}")
        with self.block("if fresh:"):
            with self.block(f"if {col(e.seen)}:"):
                for el in (*plan.steps, *plan.situations):
                    k = ev[("end", el.kind, el.name, True)]
                    self.emit(f"ob[i, {k}] = {col(el.slots.active)}")
                for o in plan.observations:
                    k = ev[("end", "observation", o.name, True)]
                    self.emit(f"ob[i, {k}] = {col(o.exists)}")
                self.emit(f"of[i, {out.f_closed}] = {col(e.episode)}")
                self.emit(f"of[i, {out.f_closed + 1}] = {col(e.last_step)} + 1.0")
                self.emit(f"of[i, {out.f_closed + 2}] = {col(e.last_t)}")
            runs: list[list] = []  # [matrix, first column, end, fill] of the slots, merged
            for slot, spec in enumerate(plan.layout.specs):
                if slot in (e.episode, e.seen):
                    continue
                matrix, start, shape = packed.columns[slot]
                end = start + int(np.prod(shape, dtype=np.int64))
                fill = _literal(spec.fill, spec.dtype)
                last = runs[-1] if runs else None
                if last and last[0] == matrix and last[2] == start and last[3] == fill:
                    last[2] = end
                else:
                    runs.append([matrix, start, end, fill])
            for matrix, start, end, fill in runs:
                if end - start == 1:
                    self.emit(f"{matrix}[r, {start}] = {fill}")
                else:
                    self.emit(f"{matrix}[r, {start}:{end}] = {fill}")
        self.emit(f"{col(e.episode)} = ep")
        self.emit(f"{col(e.seen)} = True")
        self.emit(f"first_tick = {col(e.ep_tick)} == 0")
        self.emit(f"last_step = {col(e.last_step)}")
        self.emit(f"last_t = {col(e.last_t)}")
        self.histories()
        self._observe(ev)
        level2 = [n for el in plan.elements for n in (el.start, el.general, el.end) if n]
        for node in _reachable(level2, plan.properties):  # as at the end of the previous tick
            if isinstance(node, ir.Point) and node.previous:
                el = self.intervals[(node.kind, node.element)]
                for attr in ("active", "start", "end", "start_t", "end_t"):
                    key = (node.kind, node.element, attr)
                    if key not in self.previous:
                        self.previous[key] = self.assign(col(getattr(el, attr)), "prev")
        self.hoist(level2)
        for elements in (plan.situations, plan.steps):
            for el in elements:
                self._interpret(el, ev)
        self._paths()
        self.hoist(
            [o.constraint for sol in plan.solutions for o in sol.outputs]
            + [o.value for sol in plan.solutions for o in sol.outputs if o.rank == 0]
            + [c.when for sol in plan.solutions for c in sol.corrections]
            + [sh.potential for sh in plan.shaping]
        )
        self._diagnose()
        for k, el in enumerate(plan.elements):
            self.emit(f"ob[i, {out.b_active + k}] = {col(el.slots.active)}")
        self.emit(f"{col(e.ep_tick)} = {col(e.ep_tick)} + 1")
        self.emit(f"{col(e.last_step)} = st")
        self.emit(f"{col(e.last_t)} = tt")
        return self.lines

    def _paths(self) -> None:
        col = self.packed.col
        for path in self.plan.paths:
            active = col(path.interval.active)
            with self.block(f"if {active}:"):
                restart = f"{col(path.interval.start)} == st"
                value = self._materialise(self.num(ir.Field(name=path.field, shape=(3,))))
                if value.absent or value.shape != (3,):
                    coords = ["NAN"] * 3
                else:
                    coords = [value.at((c,)) for c in range(3)]
                base = self.packed.columns[path.stats[0][1]][1]
                self.emit(f"add_point(F, r, {base}, {', '.join(coords)}, {restart})")
