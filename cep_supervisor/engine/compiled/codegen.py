"""Generate, from a plan, one Python function that numba compiles: a whole tick (episode
boundaries, histories, the three levels, the paths, consolidation, corrections and events)
as one loop over the batch's rows, each row's values as scalars (docs/architecture.md).

The generated tick works in place on the packed state (`PackedLayout`: one float64, one int64
and one bool matrix, a column range per slot of the plan's layout) and writes its answers into
three output matrices whose columns `Outputs` names. Every IR node kind has its method here,
found through a table, as in the numpy executor's kernels; the semantics are the numpy
executor's, which the tests hold it to.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from contextlib import nullcontext as _nothing
from dataclasses import dataclass, field
from itertools import product

import numpy as np

from ...lang import ir
from .. import trajectory as T
from ..plan import TERM_FAILURE, TERM_SUCCESS, Plan

CODEGEN_VERSION = 1  # part of the cache key: a change to the generated code changes it
SMALL = 16  # vector values up to this many elements are kept in variables


class Unsupported(Exception):
    """A model (or field shapes) the compiled executor cannot take; the reason says why."""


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

    # float64: reward, correction per action, a graded value per graded output, and the closed
    # episode's number, end step and time (for the events of an episode boundary)
    @property
    def f_width(self) -> int:
        return 1 + self.n_actions + len(self.graded) + 3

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


# ------------------------------------------------------------------------------------- values
class Value:
    """A numeric node's value in one row: a scalar expression, or an array of per-sample
    `shape` whose element `at(index)` is an expression."""

    def __init__(self, shape: tuple, at, absent: bool = False):
        self.shape = shape
        self._at = at
        self.absent = absent  # a field never seen: missing, of no known shape

    def at(self, index: tuple = ()) -> str:
        return self._at(index)

    @classmethod
    def scalar(cls, expr: str) -> Value:
        return cls((), lambda index: expr)

    def indices(self):
        return product(*(range(d) for d in self.shape))


NAN_VALUE = Value((), lambda index: "NAN", absent=True)


def _broadcast(a: tuple, b: tuple) -> tuple:
    out = []
    for x, y in zip(
        reversed((1,) * (len(b) - len(a)) + a), reversed((1,) * (len(a) - len(b)) + b), strict=True
    ):
        if x != y and 1 not in (x, y):
            raise Unsupported(f"shapes {a} and {b} do not broadcast")
        out.append(max(x, y))
    return tuple(reversed(out))


def _source_index(shape: tuple, out: tuple, index: tuple) -> tuple:
    """The index into an operand of `shape` that broadcasting to `out` reads at `index`."""
    offset = len(out) - len(shape)
    return tuple(0 if d == 1 else index[offset + k] for k, d in enumerate(shape))


_ALLEN = {
    "before": "({e1} < {s2})",
    "after": "({e2} < {s1})",
    "meets": "({e1} == {s2})",
    "met-by": "({e2} == {s1})",
    "overlaps": "(({s1} < {s2}) and ({s2} < {e1}) and ({e1} < {e2}))",
    "overlapped-by": "(({s2} < {s1}) and ({s1} < {e2}) and ({e2} < {e1}))",
    "starts": "(({s1} == {s2}) and ({e1} < {e2}))",
    "started-by": "(({s1} == {s2}) and ({e2} < {e1}))",
    "during": "(({s2} < {s1}) and ({e1} < {e2}))",
    "contains": "(({s1} < {s2}) and ({e2} < {e1}))",
    "finishes": "(({s2} < {s1}) and ({e1} == {e2}))",
    "finished-by": "(({s1} < {s2}) and ({e1} == {e2}))",
    "equals": "(({s1} == {s2}) and ({e1} == {e2}))",
}
_CMP_T = {"<": "<", "<=": "<=", ">": ">", ">=": ">=", "==": "=="}
_CMP_F = {"<": ">=", "<=": ">", ">": "<=", ">=": "<", "!=": "=="}


# ---------------------------------------------------------------------------------- generator
class Generator:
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
        self.history_slot = {id(h.node): h.slot for h in plan.histories}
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
        )
        self._num_table = {
            ir.Const: self._const,
            ir.Field: self._field,
            ir.StepCount: lambda node: Value.scalar("st"),
            ir.Time: lambda node: Value.scalar("tt"),
            ir.Prop: self._prop,
            ir.Point: self._point,
            ir.Neg: self._neg,
            ir.Arith: self._arith,
            ir.Vector: self._vector,
            ir.Index: self._index,
            ir.TruthValue: self._truth_value,
            ir.Call: self._call,
            ir.First: self._history,
            ir.Lag: self._history,
        }
        self._truth_table = {
            ir.Not: self._not,
            ir.Logic: self._logic,
            ir.Compare: self._compare,
            ir.IsFinite: self._isfinite,
            ir.Allen: self._allen,
            ir.Trajectory: self._trajectory,
        }

    # ------------------------------------------------------------------------------ layout
    def _packed_layout(self) -> PackedLayout:
        packed = PackedLayout()
        shapes = {h.slot: self._history_shape(h.node) for h in self.plan.histories}
        for slot, spec in enumerate(self.plan.layout.specs):
            shape = spec.shape if spec.shape is not None else shapes[slot]
            packed.add(slot, spec.dtype, shape)
        offsets = (0, 1, 4, 7, 10, 19, 46)  # trajectory.STAT_SHAPES, one after the other
        for path in self.plan.paths:  # the runtime reads a path's sums as one column range
            starts = [packed.columns[slot][1] for _, slot in path.stats]
            if starts != [starts[0] + k for k in offsets]:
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

    # ------------------------------------------------------------------------------ shapes
    def shape(self, node) -> tuple:
        """A value's per-sample shape for these field shapes."""
        return self.num_shape(node)

    def num_shape(self, node) -> tuple:  # noqa: C901 - one rule per kind of node
        if isinstance(node, ir.Field):
            shape = self.field_shapes.get(node.name)
            return () if shape is None else tuple(shape)
        if isinstance(node, ir.Const | ir.StepCount | ir.Time | ir.Prop | ir.ObserverProp):
            return ()
        if isinstance(node, ir.Point | ir.TruthValue):
            return ()
        kids = [self.num_shape(c) for c in node.children]
        if isinstance(node, ir.Neg | ir.First | ir.Lag):
            return kids[0]
        if isinstance(node, ir.Arith):
            return _broadcast(kids[0], kids[1])
        if isinstance(node, ir.Vector):
            return (len(kids),)
        if isinstance(node, ir.Index):
            if self._absent(node.children[0]):
                return ()
            return _index_shape(kids[0], node.index)
        if isinstance(node, ir.Call):
            name = node.func
            if name in ("abs", "sqrt"):
                return kids[0]
            if name == "norm" or (name in ("min", "max") and len(kids) == 1):
                return kids[0][:-1] if kids[0] else ()
            if name in ("min", "max", "clip"):
                out = kids[0]
                for s in kids[1:]:
                    out = _broadcast(out, s)
                return out
            if name == "min_distance":
                return ()
            if name == "nearest":
                pts, p = kids
                if self._absent(node.children[0]) and self._absent(node.children[1]):
                    return ()
                return p if self._absent(node.children[0]) else pts[1:]
        raise Unsupported(f"no shape rule for {type(node).__name__}")

    def _absent(self, node) -> bool:
        """A field never seen: nil in every sample, of no known shape (missing)."""
        return isinstance(node, ir.Field) and self.field_shapes.get(node.name) is None

    # ------------------------------------------------------------------------------ emission
    def emit(self, line: str) -> None:
        self.lines.append("    " * self.indent + line)

    def var(self, prefix: str = "v") -> str:
        self.n_vars += 1
        return f"{prefix}{self.n_vars}"

    @contextmanager
    def block(self, header: str):
        self.emit(header)
        self.indent += 1
        self.scopes.append({})
        size = len(self.lines)
        try:
            yield
        finally:
            if len(self.lines) == size:
                self.emit("pass")
            self.scopes.pop()
            self.indent -= 1

    def _known(self, key):
        for scope in reversed(self.scopes):
            if key in scope:
                return scope[key]
        return None

    def _remember(self, key, value):
        self.scopes[-1][key] = value
        return value

    def assign(self, expr: str, prefix: str = "v") -> str:
        name = self.var(prefix)
        self.emit(f"{name} = {expr}")
        return name

    # ------------------------------------------------------------------------------ numbers
    def num(self, node) -> Value:
        key = ("num", id(node))
        found = self._known(key)
        if found is not None:
            return found
        value = self._num_table[type(node)](node)
        if value.shape == () and not value.absent and not _simple(value.at()):
            value = Value.scalar(self.assign(value.at()))  # a scalar: once, in a variable
        return self._remember(key, value)

    def hoist(self, roots) -> None:
        """Compute here, in the row's scope, every value that several constraints below read
        (small enough to keep in variables): once a row, and written once in the code."""
        for node in _reachable(roots, self.plan.properties):
            if node.type != ir.NUM or isinstance(node, ir.Const | ir.Field):
                continue
            if self.refs.get(id(node), 0) > 1 and int(np.prod(self.num_shape(node))) <= SMALL:
                self._remember(("num", id(node)), self._materialise(self.num(node)))

    def _materialise(self, value: Value) -> Value:
        """A small array's elements in variables (read more than once)."""
        if not value.shape or int(np.prod(value.shape)) > SMALL:
            return value
        names = {index: self.assign(value.at(index)) for index in value.indices()}
        return Value(value.shape, lambda index: names[tuple(index)])

    @staticmethod
    def _const(node: ir.Const) -> Value:
        return Value.scalar(repr(float(node.value)) if math.isfinite(node.value) else "NAN")

    def _field(self, node: ir.Field) -> Value:
        shape = self.field_shapes.get(node.name)
        if shape is None:
            return NAN_VALUE
        arg = f"f_{_ident(node.name)}"
        if not shape:  # a scalar: read once (infinities are missing data: inf * NaN)
            x = self.assign(f"{arg}[i]", "x")
            self.emit(f"{x} = {x} * (({x} - {x}) + 1.0)")
            return Value.scalar(x)

        def at(index):
            return f"fin({arg}[{', '.join(['i', *map(str, index)])}])"

        return Value(tuple(shape), at)

    def _prop(self, node: ir.Prop) -> Value:
        source = self.plan.properties[(node.observation, node.prop)]
        value = self.num(source)
        if value.shape != ():
            raise Unsupported(
                f"property {node.observation}.{node.prop} has shape {list(value.shape)} for "
                "these fields, not a scalar"
            )
        if self.always_present[node.observation]:
            return value
        # + NaN where the observation is not present this tick, + 0 where it is (as numpy's)
        return Value.scalar(f"({value.at()} + unknown_{_ident(node.observation)})")

    def _present(self, observation: str) -> str:
        return f"present_{_ident(observation)}"

    def _point(self, node: ir.Point) -> Value:
        slots = self.intervals[(node.kind, node.element)]
        col = self.packed.col
        if node.previous:
            get = self._previous_interval(node.kind, node.element)
            if node.which == "start":
                return Value.scalar(get["start_t" if node.seconds else "start"])
            now = "last_t" if node.seconds else "(last_step + 1.0)"
            end = get["end_t" if node.seconds else "end"]
            return Value.scalar(f"({now} if {get['active']} else {end})")
        if node.which == "start":
            return Value.scalar(col(slots.start_t if node.seconds else slots.start))
        now = "tt" if node.seconds else "(st + 1.0)"
        end = col(slots.end_t if node.seconds else slots.end)
        return Value.scalar(f"({now} if {col(slots.active)} else {end})")

    def _previous_interval(self, kind: str, name: str) -> dict:
        """The locals holding an interval as it was at the end of the previous tick (taken
        before level II moves it)."""
        return {
            attr: self.previous[(kind, name, attr)]
            for attr in ("active", "start", "end", "start_t", "end_t")
        }

    def _neg(self, node: ir.Neg) -> Value:
        x = self.num(node.children[0])
        return Value(x.shape, lambda index: f"(-{x.at(index)})")

    def _arith(self, node: ir.Arith) -> Value:
        a, b = (self._materialise(self.num(c)) for c in node.children)
        out = _broadcast(a.shape, b.shape)
        divisor = node.children[1]
        safe = isinstance(divisor, ir.Const) and divisor.value != 0

        def at(index):
            x = a.at(_source_index(a.shape, out, index))
            y = b.at(_source_index(b.shape, out, index))
            if node.op == "/" and not safe:
                return f"({x} / {y} if {y} != 0.0 else NAN)" if _simple(y) else f"divide({x}, {y})"
            return f"({x} {node.op} {y})"

        return Value(out, at)

    def _vector(self, node: ir.Vector) -> Value:
        items = [self.num(c) for c in node.children]
        for item in items:
            if item.shape != ():
                raise Unsupported("a vector of non-scalars")
        return Value((len(items),), lambda index: items[index[0]].at())

    def _index(self, node: ir.Index) -> Value:
        target = node.children[0]
        if self._absent(target):
            return NAN_VALUE  # nil in every sample, its shape not known: missing
        x = self.num(target)
        shape = _index_shape(x.shape, node.index)
        picks = []  # per indexed dimension: an int, or the list of positions a slice takes
        for dim, idx in zip(x.shape, node.index, strict=False):
            if isinstance(idx, int):
                picks.append(idx % dim)
            else:
                picks.append(list(range(*slice(*idx).indices(dim))))
        rest = len(x.shape) - len(node.index)

        def at(index):
            src, k = [], 0
            for pick in picks:
                if isinstance(pick, int):
                    src.append(pick)
                else:
                    src.append(pick[index[k]])
                    k += 1
            src += list(index[k : k + rest])
            return x.at(tuple(src))

        return Value(shape, at)

    def _truth_value(self, node: ir.TruthValue) -> Value:
        t, _ = self.truth(node.children[0], need_f=False)
        return Value.scalar(f"(1.0 if {t} else 0.0)")

    def _history(self, node) -> Value:
        """A `lag` or `first`: its value this tick, read (and the history updated) where the
        tick starts (`histories`)."""
        found = self._known(("num", id(node)))
        if found is None:
            raise Unsupported("a history read before the histories ran")
        return found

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

    def _call(self, node: ir.Call) -> Value:
        name = node.func
        if name in ("nearest", "min_distance"):
            return self._nearest(node)
        args = [self._materialise(self.num(c)) for c in node.children]
        if name == "abs":
            (x,) = args
            return Value(x.shape, lambda index: f"abs({x.at(index)})")
        if name == "sqrt":
            (x,) = args
            return Value(x.shape, lambda index: f"sqrt_({x.at(index)})")
        if name == "norm":
            (x,) = args
            if not x.shape:
                return Value((), lambda index: f"abs({x.at(())})")
            last = x.shape[-1]

            def norm(index):
                terms = [
                    f"{x.at(tuple(index) + (j,))} * {x.at(tuple(index) + (j,))}"
                    for j in range(last)
                ]
                return f"math.sqrt({' + '.join(terms)})" if terms else "0.0"

            return Value(x.shape[:-1], norm)
        if name in ("min", "max"):
            func = "minimum" if name == "min" else "maximum"
            if len(args) == 1:
                (x,) = args
                if not x.shape:
                    return x
                last = x.shape[-1]

                def reduce(index):
                    expr = x.at(tuple(index) + (0,))
                    for j in range(1, last):
                        expr = f"{func}({expr}, {x.at(tuple(index) + (j,))})"
                    return expr

                return Value(x.shape[:-1], reduce)
            out = args[0].shape
            for a in args[1:]:
                out = _broadcast(out, a.shape)

            def pairwise(index):
                expr = args[0].at(_source_index(args[0].shape, out, index))
                for a in args[1:]:
                    expr = f"{func}({expr}, {a.at(_source_index(a.shape, out, index))})"
                return expr

            return Value(out, pairwise)
        if name == "clip":
            x, lo, hi = args
            out = _broadcast(_broadcast(x.shape, lo.shape), hi.shape)

            def clipped(index):
                parts = [v.at(_source_index(v.shape, out, index)) for v in (x, lo, hi)]
                return f"clip({', '.join(parts)})"

            return Value(out, clipped)
        raise Unsupported(f"function {name}() has no compiled form")

    def _nearest(self, node: ir.Call) -> Value:
        """nearest(points, p) / min_distance(points, p): the row of points nearest p, rows
        with a missing coordinate skipped; missing where there is none."""
        points_node, p_node = node.children
        key = ("nearest", id(points_node), id(p_node))
        found = self._known(key)
        if found is None:
            found = self._remember(key, self._nearest_search(points_node, p_node, node.func))
        best, row, d = found
        if node.func == "min_distance":
            return Value.scalar(best)
        if row is None:
            return NAN_VALUE if d is None else Value((d,), lambda index: "NAN")
        return Value((d,), lambda index: row[index[0]])

    def _nearest_search(self, points_node, p_node, name: str):
        absent_pts, absent_p = self._absent(points_node), self._absent(p_node)
        if absent_pts and absent_p:
            return "NAN", None, None
        points = self.num(points_node)
        p = self._materialise(self.num(p_node))
        if absent_pts or absent_p:  # nil in every sample: no point is nearest
            d = p.shape[0] if absent_pts else points.shape[1]
            return "NAN", None, d
        if len(points.shape) != 2 or p.shape != points.shape[1:]:
            raise Unsupported(
                f"{name}(points, p) needs points of shape [k, d] and p of shape [d]; these "
                f"fields give {list(points.shape)} and {list(p.shape)}"
            )
        k, d = points.shape
        best, idx = self.assign("INF", "best"), self.assign("-1", "nearest")
        row = [self.assign("NAN", "row") for _ in range(d)]
        loop = self.var("j")
        try:  # a field: each point read by a variable index, in a loop
            rows = [[points.at((loop, c)) for c in range(d)]]
            header = f"for {loop} in range({k}):"
        except (KeyError, TypeError, IndexError):  # computed points: one block per point
            rows = [[points.at((j, c)) for c in range(d)] for j in range(k)]
            header = None
        for j, coords in enumerate(rows):
            with self.block(header) if header else _nothing():
                xs = [self.assign(x, "x") for x in coords]
                diffs = [f"({x} - {p.at((c,))})" for c, x in enumerate(xs)]
                d2 = self.assign(" + ".join(f"{v} * {v}" for v in diffs) or "0.0", "d")
                with self.block(f"if {d2} < {best}:"):  # (NaN never is)
                    self.emit(f"{best} = {d2}")
                    self.emit(f"{idx} = {loop if header else j}")
                    for c in range(d):
                        self.emit(f"{row[c]} = {xs[c]}")
        distance = self.assign(f"math.sqrt({best}) if {idx} >= 0 else NAN")
        return distance, row, d

    # ------------------------------------------------------------------------------ truth
    def truth(self, node, need_t: bool = True, need_f: bool = True) -> tuple[str, str]:
        """(known true, known false) of a constraint in this row, each a boolean expression
        (the side not needed may be "False")."""
        key = ("truth", id(node))
        found = self._known(key)
        if found is not None and (not need_t or found[0]) and (not need_f or found[1]):
            return found
        t, f = self._truth_table[type(node)](node)
        t = self.assign(t, "t") if need_t else None
        f = self.assign(f, "f") if need_f else None
        if found is not None:
            t, f = t or found[0], f or found[1]
        self._remember(key, (t, f))
        return t or "False", f or "False"

    def _not(self, node: ir.Not):
        t, f = self.truth(node.children[0])
        return f, t

    def _logic(self, node: ir.Logic):
        (at, af), (bt, bf) = (self.truth(c) for c in node.children)
        if node.op == "and":
            return f"({at} and {bt})", f"({af} or {bf})"
        return f"({at} or {bt})", f"({af} and {bf})"

    def _compare(self, node: ir.Compare):
        a, b = (self.num(c).at() for c in node.children)
        t = f"({a} {_CMP_T[node.op]} {b})" if node.op in _CMP_T else f"(({a} < {b}) or ({a} > {b}))"
        f = f"({a} {_CMP_F[node.op]} {b})" if node.op in _CMP_F else f"(({a} < {b}) or ({a} > {b}))"
        return t, f

    def _isfinite(self, node: ir.IsFinite):
        x = self.num(node.children[0])
        if x.absent:
            return "False", "True"
        parts = [f"isfin({x.at(index)})" for index in (x.indices() if x.shape else [()])]
        t = self.assign(" and ".join(parts) or "True", "t")
        return t, f"(not {t})"

    def _allen(self, node: ir.Allen):
        s1, e1, s2, e2 = (self.num(c).at() for c in node.children)
        holds = self.assign(_ALLEN[node.relation].format(s1=s1, e1=e1, s2=s2, e2=e2), "t")
        return holds, f"((not {holds}) and {s1} == {s1} and {s2} == {s2})"

    def _trajectory(self, node: ir.Trajectory):
        path = self.paths[(node.observation, node.step)]
        names = self.guarded.get(("path", id(path)))
        if names is None:
            names = [self.var("p") for _ in range(7)]
            flag = self.var("done")
            self.guarded[("path", id(path))] = (flag, names)
            self.row_init += [f"{flag} = False", f"{names[0]} = False"]
            self.row_init += [f"{n} = 0.0" for n in names[1:]]
        flag, names = self.guarded[("path", id(path))]
        known, angle, radius, length, dx, dy, dz = names
        base = self.packed.columns[path.stats[0][1]][1]
        with self.block(f"if not {flag}:"):
            self.emit(f"{', '.join(names)} = path_features(F, r, {base}, {float(path.epsilon)!r})")
            self.emit(f"{flag} = True")
        checks = []
        if node.arc is not None:
            for value, (op, bound) in zip((angle, radius, length), node.arc, strict=True):
                checks.append(f"({value} {op} {float(bound)!r})")
        if node.fuzzy is not None:
            for op, columns, values in T._membership_bounds(node.fuzzy):
                for k, v in zip(columns.tolist(), values.tolist(), strict=True):
                    ux, uy, uz = (repr(float(c)) for c in T.UNIT_CLASSES[k])
                    degree = f"membership({dx}, {dy}, {dz}, {ux}, {uy}, {uz})"
                    checks.append(f"({degree} {op} {float(v)!r})")
        ok = self.assign(" and ".join(checks) or "True", "t")
        return f"({known} and {ok})", f"({known} and not {ok})"

    # ------------------------------------------------------------------------------ the tick
    def generate(self) -> str:
        """The source of the module with the tick function."""
        body = self._body()
        args = ["rows", "F", "I", "B", *(f"f_{_ident(n)}" for n in self.fields)]
        args += ["step", "t", "episode", "reset", "of", "oi", "ob"]
        head = [
            '"""Generated by cep_supervisor.engine.compiled.codegen: do not edit."""',
            "import math",
            "import numpy as np",
            "from numba import njit",
            "from cep_supervisor.engine.compiled.runtime import (",
            "    NAN, INF, fin, isfin, minimum, maximum, divide, sqrt_, clip,",
            "    add_point, path_features, membership,",
            ")",
            "",
            "",
            '@njit(cache=True, nogil=True, error_model="numpy")',
            f"def tick({', '.join(args)}):",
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
        )
        self._diagnose()
        for k, el in enumerate(plan.elements):
            self.emit(f"ob[i, {out.b_active + k}] = {col(el.slots.active)}")
        self.emit(f"{col(e.ep_tick)} = {col(e.ep_tick)} + 1")
        self.emit(f"{col(e.last_step)} = st")
        self.emit(f"{col(e.last_t)} = tt")
        return self.lines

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


def _simple(expr: str) -> bool:
    """A literal or a variable: nothing to compute."""
    return expr.replace(".", "").replace("_", "").replace("-", "").isalnum()


def _literal(value, dtype) -> str:
    """A state column's fill as a literal of its matrix's type."""
    if dtype is bool:
        return "True" if value else "False"
    if dtype is np.int64:
        return str(int(value))
    return "NAN" if math.isnan(value) else repr(float(value))


def _ident(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name)


def _index_shape(shape: tuple, index: tuple) -> tuple:
    if len(index) > len(shape):
        raise Unsupported(f"too many indices for a value of shape {list(shape)}")
    out = []
    for dim, idx in zip(shape, index, strict=False):
        if isinstance(idx, int):
            if not -dim <= idx < dim:
                raise Unsupported(f"index {idx} is out of range for a dimension of size {dim}")
        else:
            out.append(len(range(*slice(*idx).indices(dim))))
    return tuple(out) + tuple(shape[len(index) :])


def _reachable(roots, properties):
    from ..plan import reachable

    return reachable(list(roots), properties)


def _nodes(plan: Plan):
    return _reachable(list(plan.roots) + [h.node for h in plan.histories], plan.properties)


def _references(plan: Plan) -> dict[int, int]:
    """How many parents (and roots) read each node, through the properties."""
    refs: dict[int, int] = {}
    seen = set()
    stack = list(plan.roots) + [h.node for h in plan.histories]
    while stack:
        node = stack.pop()
        refs[id(node)] = refs.get(id(node), 0) + 1
        if id(node) in seen:
            continue
        seen.add(id(node))
        children = list(node.children)
        if isinstance(node, ir.Prop):
            children.append(plan.properties[(node.observation, node.prop)])
        stack.extend(children)
    return refs
