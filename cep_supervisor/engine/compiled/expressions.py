"""The compiled executor's generator, the expressions (as the numpy executor's `kernels.py`):
each IR node's value in one row as Python expressions over scalars, numbers (`num`) and
three-valued truth (`truth`: known true, known false), one method per kind of node found
through a table. Shapes follow the language's rules (`lang/shapes.py`)."""

from __future__ import annotations

import math
from contextlib import nullcontext as _nothing

import numpy as np

from ...lang import ir
from ...lang import shapes as S
from .. import trajectory as T
from ..executor import Unsupported
from ..plan import Plan
from .emit import NAN_VALUE, SMALL, Value, _ident, _simple


def _broadcast_(a: tuple, b: tuple) -> tuple:
    return _shaped(S.broadcast, a, b)


def _index_shape_(shape: tuple, index: tuple) -> tuple:
    return _shaped(S.index_shape, shape, index)


def _shaped(rule, *args):
    """A shape rule of the language; what it refuses is a reason the compiled executor
    cannot take these field shapes."""
    try:
        return rule(*args)
    except S.ShapeError as exc:
        raise Unsupported(str(exc)) from None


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


class Expressions:
    """Numbers and truth of the plan's IR nodes in the generated row loop."""

    def _expression_tables(self) -> None:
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

    def shape(self, node) -> tuple:
        """A value's per-sample shape for these field shapes."""
        return self.num_shape(node)

    def num_shape(self, node) -> tuple:
        """The language's shape rules (`lang/shapes.py`) over these field shapes; a field
        never seen is a NaN scalar, but where it is indexed or searched (its shape unknown)."""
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
            return _shaped(S.broadcast, kids[0], kids[1])
        if isinstance(node, ir.Vector):
            return (len(kids),)
        if isinstance(node, ir.Index):
            if self._absent(node.children[0]):
                return ()
            return _shaped(S.index_shape, kids[0], node.index)
        if isinstance(node, ir.Call):
            if node.func in ("nearest", "min_distance"):
                kids = [
                    None if self._absent(c) else k for c, k in zip(node.children, kids, strict=True)
                ]
            shape = _shaped(S.call_shape, node.func, kids)
            return () if shape is None else shape
        raise Unsupported(f"no shape rule for {type(node).__name__}")

    def _absent(self, node) -> bool:
        """A field never seen: nil in every sample, of no known shape (missing)."""
        return isinstance(node, ir.Field) and self.field_shapes.get(node.name) is None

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
        out = _broadcast_(a.shape, b.shape)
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
        shape = _index_shape_(x.shape, node.index)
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
                out = _broadcast_(out, a.shape)

            def pairwise(index):
                expr = args[0].at(_source_index(args[0].shape, out, index))
                for a in args[1:]:
                    expr = f"{func}({expr}, {a.at(_source_index(a.shape, out, index))})"
                return expr

            return Value(out, pairwise)
        if name == "clip":
            x, lo, hi = args
            out = _broadcast_(_broadcast_(x.shape, lo.shape), hi.shape)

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
            self.emit(
                f"{', '.join(names)} = path_features(F, r, {base}, {float(path.epsilon)!r}, work)"
            )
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
