"""The type checker: syntax trees of constraints and property expressions into typed IR nodes.

Names are resolved to fields, observation properties or intervals, units applied, shapes
inferred where the model declares its fields; every problem is a `TypeProblem` placed inside
its string. Each kind of syntax node has its own method, found through a table.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

from . import ir
from . import syntax as S
from .ir import BOOL, NUM
from .shapes import ShapeError, broadcast, call_shape, index_shape

#: Functions of property expressions and constraints (docs/language.md).
FUNCTIONS = (
    "abs",
    "sqrt",
    "norm",
    "min",
    "max",
    "clip",
    "isfinite",
    "lag",
    "first",
    "nearest",
    "min_distance",
    "Duration",
)
_CANONICAL = {name.lower(): name for name in FUNCTIONS}  # keywords: written in any case


def _as_value(b: ir.Builder, node: ir.Node) -> ir.Node:
    """isfinite(x) where a value is expected: 1 where x is finite, else 0; any other node as
    it is."""
    if not isinstance(node, ir.IsFinite):
        return node
    return b.make(ir.TruthValue, (node,), ())


class TypeProblem(Exception):
    """A constraint is well-formed but means nothing; position is inside its string."""

    def __init__(self, message: str, line: int = 1, column: int = 1):
        super().__init__(message)
        self.message = message
        self.line = line
        self.column = column


@dataclass
class Scope:
    """What the names of one constraint may refer to."""

    kind: str  # "property" (over fields) or "constraint" (over instances)
    instances: dict[str, tuple[str, str]] = field(default_factory=dict)  # name -> (kind, target)
    fields: dict[str, tuple] | None = None  # declared field shapes; None: any name is a field
    prev_intervals: bool = False  # level II: intervals as of the end of the previous tick
    observations: dict | None = None  # name -> {property -> shape}, for constraints
    trajectory_step: str | None = None  # the step whose path FUZZY:: instances follow


def suggest(name: str, options) -> str:
    """(did you mean ...?) for the closest of `options`, or nothing."""
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _shaped(rule, *args, node: S.Node, nodes=()):
    """A shape rule (`shapes.py`) applied at `node`: its ShapeError as this model's
    TypeProblem, placed at the operand at fault where it names one."""
    try:
        return rule(*args)
    except ShapeError as exc:
        at = nodes[exc.arg] if exc.arg is not None and nodes else node
        raise TypeProblem(str(exc), at.line, at.column) from None


class Checker:
    """Type-checks syntax trees into IR nodes for one model."""

    def __init__(self, builder: ir.Builder, dt: float):
        self.b = builder
        self.dt = dt
        self._table = {
            S.Logic: self._logic,
            S.Not: self._not,
            S.Compare: self._compare,
            S.Allen: self._allen,
            S.Trajectory: self._trajectory,
            S.Num: self._num,
            S.Neg: self._neg,
            S.BinOp: self._binop,
            S.Vector: self._vector,
            S.Subscript: self._subscript,
            S.Name: self._name,
            S.Attr: self._attribute,
            S.Call: self._call,
        }

    # ----------------------------------------------------------------------------------- entry
    def boolean(self, tree: S.Node, scope: Scope) -> ir.Node:
        out = self._expr(tree, scope, seconds=False)
        if out.type != BOOL:
            raise TypeProblem(
                "expected a constraint (a comparison, an Allen relation or a "
                "trajectory), got a value",
                tree.line,
                tree.column,
            )
        return out

    def number(self, tree: S.Node, scope: Scope) -> ir.Node:
        return self._value(self._expr(tree, scope, seconds=False), tree)

    # ----------------------------------------------------------------------------------- walk
    def _expr(self, t: S.Node, scope: Scope, seconds: bool) -> ir.Node:
        method = self._table.get(type(t))
        if method is None:
            raise TypeProblem(f"unsupported expression {type(t).__name__}", t.line, t.column)
        return method(t, scope, seconds)

    def _logic(self, t: S.Logic, scope: Scope, seconds: bool) -> ir.Node:
        left = self._expr(t.left, scope, seconds)
        right = self._expr(t.right, scope, seconds)
        for side, sub in ((left, t.left), (right, t.right)):
            if side.type != BOOL:
                raise TypeProblem(
                    f"{t.op.upper()} needs constraints on both sides, got a value",
                    sub.line,
                    sub.column,
                )
        return self.b.make(ir.Logic, (left, right), op=t.op)

    def _not(self, t: S.Not, scope: Scope, seconds: bool) -> ir.Node:
        inner = self._expr(t.operand, scope, seconds)
        if inner.type != BOOL:
            raise TypeProblem("NOT needs a constraint, got a value", t.line, t.column)
        return self.b.make(ir.Not, (inner,))

    def _compare(self, t: S.Compare, scope: Scope, seconds: bool) -> ir.Node:
        secs = self._comparison_unit(t, scope)
        left = _as_value(self.b, self._expr(t.left, scope, secs))
        right = _as_value(self.b, self._expr(t.right, scope, secs))
        for side, sub in ((left, t.left), (right, t.right)):
            if side.type != NUM:
                raise TypeProblem(
                    "a comparison compares values, not constraints", sub.line, sub.column
                )
            if side.shape not in (None, ()):
                raise TypeProblem(
                    f"a comparison needs scalars, got a value of shape {side.shape}",
                    sub.line,
                    sub.column,
                )
        return self.b.make(ir.Compare, (left, right), op=t.op)

    def _allen(self, t: S.Allen, scope: Scope, seconds: bool) -> ir.Node:
        self._require_constraint(t, scope)
        s1, e1 = self._interval_points(t.left, t, scope, seconds=False)
        s2, e2 = self._interval_points(t.right, t, scope, seconds=False)
        return self.b.make(ir.Allen, (s1, e1, s2, e2), relation=t.relation)

    def _trajectory(self, t: S.Trajectory, scope: Scope, seconds: bool) -> ir.Node:
        self._require_constraint(t, scope)
        kind, target = self._instance(t.instance, t, scope)
        if kind == "fuzzy" and scope.trajectory_step is None:
            raise TypeProblem(
                "trajectory constraints belong in the conditions and "
                "corrections of a solution: they follow the path during its "
                "step",
                t.line,
                t.column,
            )
        if kind != "fuzzy":
            raise TypeProblem(
                f"{t.instance!r} is not a FUZZY:: trajectory observation; Arc and Fuzzy need one",
                t.line,
                t.column,
            )
        if t.fuzzy is not None and len(t.fuzzy) != 26:
            raise TypeProblem(
                f"Fuzzy takes exactly 26 bounds, one per direction class; got {len(t.fuzzy)}",
                t.line,
                t.column,
            )
        arc = tuple((bd.op, bd.value) for bd in t.arc) if t.arc else None
        fuzzy = tuple(tuple((bd.op, bd.value) for bd in fb) for fb in t.fuzzy) if t.fuzzy else None
        return self.b.make(
            ir.Trajectory, observation=target, step=scope.trajectory_step, arc=arc, fuzzy=fuzzy
        )

    def _num(self, t: S.Num, scope: Scope, seconds: bool) -> ir.Node:
        if t.unit in ("s", "ms"):
            if not seconds:
                raise TypeProblem(
                    f"a number in {t.unit} needs a time (Start, End or "
                    "Duration) in the same comparison",
                    t.line,
                    t.column,
                )
            return self.b.const(t.value / 1000.0 if t.unit == "ms" else t.value)
        if t.unit == "steps" and seconds:
            raise TypeProblem("this comparison mixes steps and seconds", t.line, t.column)
        return self.b.const(t.value)

    def _neg(self, t: S.Neg, scope: Scope, seconds: bool) -> ir.Node:
        inner = self._value(self._expr(t.operand, scope, seconds), t.operand)
        if isinstance(inner, ir.Const):
            return self.b.const(-inner.value)
        return self.b.make(ir.Neg, (inner,), inner.shape)

    def _binop(self, t: S.BinOp, scope: Scope, seconds: bool) -> ir.Node:
        left = self._value(self._expr(t.left, scope, seconds), t.left)
        right = self._value(self._expr(t.right, scope, seconds), t.right)
        if isinstance(left, ir.Const) and isinstance(right, ir.Const):
            x, y = left.value, right.value
            if t.op == "/" and y == 0:
                raise TypeProblem("division by zero", t.right.line, t.right.column)
            return self.b.const({"+": x + y, "-": x - y, "*": x * y, "/": x / y if y else 0}[t.op])
        shape = _shaped(broadcast, left.shape, right.shape, node=t)
        return self.b.make(ir.Arith, (left, right), shape, op=t.op)

    def _vector(self, t: S.Vector, scope: Scope, seconds: bool) -> ir.Node:
        items = [self._value(self._expr(i, scope, seconds), i) for i in t.items]
        for node, sub in zip(items, t.items, strict=True):
            if node.shape not in (None, ()):
                raise TypeProblem("vector items must be scalars", sub.line, sub.column)
        return self.b.make(ir.Vector, tuple(items), (len(items),))

    def _subscript(self, t: S.Subscript, scope: Scope, seconds: bool) -> ir.Node:
        target = self._value(self._expr(t.target, scope, seconds), t.target)
        index = tuple((i.start, i.stop, i.step) if isinstance(i, slice) else i for i in t.index)
        shape = _shaped(index_shape, target.shape, index, node=t)
        return self.b.make(ir.Index, (target,), shape, index=index)

    # ----------------------------------------------------------------------------------- parts
    def _value(self, node: ir.Node, tree: S.Node) -> ir.Node:
        """`node` where a value is needed (isfinite as 1 or 0), or a TypeProblem."""
        node = _as_value(self.b, node)
        if node.type != NUM:
            raise TypeProblem("expected a value, got a constraint", tree.line, tree.column)
        return node

    @staticmethod
    def _require_constraint(t: S.Node, scope: Scope) -> None:
        if scope.kind != "constraint":
            raise TypeProblem(
                "interval and trajectory references belong in constraints, not in "
                "property expressions",
                t.line,
                t.column,
            )

    @staticmethod
    def _comparison_unit(t: S.Compare, scope: Scope) -> bool:
        """True where the comparison is in seconds: one of its numbers carries `s` or `ms`,
        next to a time (Start, End or Duration)."""
        timed: list[S.Num] = []
        has_time = False

        def walk(n):
            nonlocal has_time
            if isinstance(n, S.Num) and n.unit in ("s", "ms"):
                timed.append(n)
            if (isinstance(n, S.Call) and n.func.lower() == "duration") or (
                isinstance(n, S.Attr)
                and n.attr.lower() in ("start", "end")
                and isinstance(n.target, S.Name)  # an interval's, not a property so named
                and scope.instances.get(n.target.name, ("",))[0] in ("step", "situation")
            ):
                has_time = True
            for value in vars(n).values():
                for v in value if isinstance(value, tuple) else (value,):
                    if isinstance(v, S.Node):
                        walk(v)

        walk(t)
        if timed and not has_time:
            n = timed[0]
            raise TypeProblem(
                f"a number in {n.unit} needs a time (Start, End or Duration) in "
                "the same comparison",
                n.line,
                n.column,
            )
        return bool(timed)

    def _instance(self, name: str, t: S.Node, scope: Scope) -> tuple[str, str]:
        if scope.instances.get(name, ("",))[0] == "invalid":
            raise TypeProblem("", t.line, t.column)  # already reported where it was declared
        if name not in scope.instances:
            raise TypeProblem(
                f"unknown instance {name!r}{suggest(name, scope.instances)}; "
                f"declared: {', '.join(sorted(scope.instances)) or 'none'}",
                t.line,
                t.column,
            )
        return scope.instances[name]

    def _name(self, t: S.Name, scope: Scope, seconds: bool = False) -> ir.Node:
        b = self.b
        if t.name == "dt":
            return b.const(self.dt)
        if scope.kind == "constraint":
            if t.name in scope.instances:
                raise TypeProblem(
                    f"{t.name!r} is an instance; name one of its properties "
                    f"({t.name}.Property) or use it in Duration/[relation]",
                    t.line,
                    t.column,
                )
            raise TypeProblem(
                f"unknown name {t.name!r}{suggest(t.name, scope.instances)}; a "
                "constraint refers to instances (inst.Property)",
                t.line,
                t.column,
            )
        if t.name == "step":
            return b.make(ir.StepCount, shape=())
        if t.name == "t":
            return b.make(ir.Time, shape=())
        if scope.fields is not None and t.name not in scope.fields:
            raise TypeProblem(
                f"unknown field {t.name!r}{suggest(t.name, scope.fields)}; the "
                f"model declares: {', '.join(sorted(scope.fields))}",
                t.line,
                t.column,
            )
        shape = scope.fields.get(t.name) if scope.fields is not None else None
        return b.make(ir.Field, shape=shape, name=t.name)

    def _attribute(self, t: S.Attr, scope: Scope, seconds: bool) -> ir.Node:
        if scope.kind != "constraint" or not isinstance(t.target, S.Name):
            raise TypeProblem(
                "'.' selects a property of an instance, only in constraints", t.line, t.column
            )
        inst = t.target.name
        kind, target = self._instance(inst, t.target, scope)
        if kind in ("step", "situation"):
            if t.attr.lower() not in ("start", "end"):  # keywords: any case
                raise TypeProblem(
                    f"{inst!r} is a {kind} interval: use {inst}.Start, {inst}.End or "
                    f"Duration({inst}), not .{t.attr}",
                    t.line,
                    t.column,
                )
            return self._point(kind, target, t.attr.lower(), seconds, scope)
        if kind == "fuzzy":
            raise TypeProblem(
                f"{inst!r} is a FUZZY:: trajectory: use {inst}.Arc(...) or {inst}.Fuzzy(...)",
                t.line,
                t.column,
            )
        props = scope.observations.get(target, {}) if scope.observations else {}
        if t.attr not in props:
            raise TypeProblem(
                f"unknown property {t.attr!r} of observation {target!r}{suggest(t.attr, props)}",
                t.line,
                t.column,
            )
        return self.b.make(ir.Prop, shape=(), observation=target, prop=t.attr)

    def _point(self, kind: str, element: str, which: str, seconds: bool, scope: Scope):
        return self.b.make(
            ir.Point,
            shape=(),
            kind=kind,
            element=element,
            which=which,
            seconds=seconds,
            previous=scope.prev_intervals,
        )

    def _interval_points(self, inst: str, t: S.Node, scope: Scope, seconds: bool):
        kind, target = self._instance(inst, t, scope)
        if kind not in ("step", "situation"):
            raise TypeProblem(
                f"{inst!r} is not an interval (STEPS:: or SITUATIONS::)", t.line, t.column
            )
        return (
            self._point(kind, target, "start", seconds, scope),
            self._point(kind, target, "end", seconds, scope),
        )

    def _duration(self, t: S.Call, scope: Scope, seconds: bool) -> ir.Node:
        if scope.kind != "constraint":
            self._require_constraint(t, scope)
        if len(t.args) == 1 and isinstance(t.args[0], S.Name):
            start, end = self._interval_points(t.args[0].name, t.args[0], scope, seconds)
        elif len(t.args) == 2:
            start, end = (self._expr(a, scope, seconds) for a in t.args)
            for node, sub in ((start, t.args[0]), (end, t.args[1])):
                if not isinstance(node, ir.Point):
                    raise TypeProblem(
                        "Duration(P, Q) takes two points (X.Start or X.End)",
                        sub.line,
                        sub.column,
                    )
        else:
            raise TypeProblem(
                "Duration takes an interval instance, or two points", t.line, t.column
            )
        return self.b.make(ir.Arith, (end, start), (), op="-")

    def _lag(self, t: S.Call, scope: Scope, seconds: bool) -> ir.Node:
        if (
            len(t.args) != 2
            or not isinstance(t.args[1], S.Num)
            or t.args[1].unit
            or t.args[1].value != int(t.args[1].value)
            or t.args[1].value < 1
        ):
            raise TypeProblem(
                "lag(x, k) takes a value and a whole number of ticks k >= 1", t.line, t.column
            )
        x = self._value(self._expr(t.args[0], scope, seconds), t.args[0])
        return self.b.make(ir.Lag, (x,), x.shape, k=int(t.args[1].value))

    def _call(self, t: S.Call, scope: Scope, seconds: bool) -> ir.Node:
        b = self.b
        name = _CANONICAL.get(t.func.lower(), t.func)
        if name == "Duration":
            return self._duration(t, scope, seconds)
        if name not in FUNCTIONS:
            raise TypeProblem(
                f"unknown function {name!r}{suggest(name, FUNCTIONS)}", t.line, t.column
            )
        if name in ("lag", "first") and scope.kind != "property":
            raise TypeProblem(f"{name}() belongs in property expressions", t.line, t.column)
        if name == "lag":
            return self._lag(t, scope, seconds)
        args = [self._value(self._expr(a, scope, seconds), a) for a in t.args]
        shapes = [a.shape for a in args]
        lo, hi = _ARITY[name]
        if not lo <= len(args) <= hi:
            want = lo if lo == hi else f"at least {lo}"
            raise TypeProblem(
                f"{name}() takes {want} argument(s), got {len(args)}", t.line, t.column
            )
        if name == "isfinite":
            return b.make(ir.IsFinite, tuple(args))
        if name == "first":
            return b.make(ir.First, tuple(args), shapes[0])
        shape = _shaped(call_shape, name, shapes, node=t, nodes=t.args)
        return b.make(ir.Call, tuple(args), shape, func=name)


_ARITY = {
    "abs": (1, 1),
    "sqrt": (1, 1),
    "norm": (1, 1),
    "isfinite": (1, 1),
    "first": (1, 1),
    "clip": (3, 3),
    "nearest": (2, 2),
    "min_distance": (2, 2),
    "min": (1, 99),
    "max": (1, 99),
}
