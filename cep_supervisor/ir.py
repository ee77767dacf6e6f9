"""The typed intermediate representation of constraints and property expressions.

The type checker (`Checker`) turns syntax trees into IR nodes: names resolved to fields,
observation properties or intervals, units applied, shapes inferred where the model declares its
fields. Nodes are interned by structure, so a subexpression written twice anywhere in a model is
one node and is evaluated once per tick (common-subexpression elimination for free).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

from . import syntax as S

NUM, BOOL = "num", "bool"

#: Functions of property expressions and constraints (SPEC 4).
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


def _as_value(b: Builder, node: Node) -> Node:
    """isfinite(x) where a value is expected (SPEC 4.1 lists it among the value functions):
    1 where x is finite, else 0; any other node as it is."""
    if node.op != "isfinite":
        return node
    return b.node(("truth_value",), NUM, (), (node,))


class TypeProblem(Exception):
    """A constraint is well-formed but means nothing; position is inside its string."""

    def __init__(self, message: str, line: int = 1, column: int = 1):
        super().__init__(message)
        self.message = message
        self.line = line
        self.column = column


@dataclass(frozen=True, eq=False)
class Node:
    """An interned IR node: `key` is its structural identity, `type` NUM or BOOL."""

    key: tuple
    type: str
    shape: tuple | None = None  # non-batch shape of a NUM node; None where not known statically
    children: tuple = field(default=())

    @property
    def op(self) -> str:
        return self.key[0]

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"<{self.op} {self.key[1:]!r}>"


class Builder:
    """Creates interned nodes; one builder per model."""

    def __init__(self) -> None:
        self._nodes: dict[tuple, Node] = {}

    def node(self, key: tuple, type_: str, shape=None, children: tuple = ()) -> Node:
        ident = key + tuple(("#", id(c)) for c in children)
        found = self._nodes.get(ident)
        if found is None:
            found = self._nodes[ident] = Node(key, type_, shape, children)
        return found

    def const(self, value: float) -> Node:
        return self.node(("const", float(value)), NUM, ())


@dataclass
class Scope:
    """What the names of one constraint may refer to."""

    kind: str  # "property" (over fields) or "constraint" (over instances)
    instances: dict[str, tuple[str, str]] = field(default_factory=dict)  # name -> (kind, target)
    fields: dict[str, tuple] | None = None  # declared field shapes; None: any name is a field
    prev_intervals: bool = False  # level II: intervals as of the end of the previous tick
    observations: dict | None = None  # name -> {property -> shape}, for constraints
    trajectory_step: str | None = None  # the step whose path FUZZY:: instances follow


def _suggest(name: str, options) -> str:
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _broadcast(a: tuple | None, b: tuple | None, node: S.Node) -> tuple | None:
    if a is None or b is None:
        return None
    out = []
    for x, y in zip(
        reversed((1,) * (len(b) - len(a)) + a), reversed((1,) * (len(a) - len(b)) + b), strict=True
    ):
        if x != y and 1 not in (x, y):
            raise TypeProblem(f"shapes {a} and {b} do not broadcast", node.line, node.column)
        out.append(max(x, y))
    return tuple(reversed(out))


def _index_shape(shape: tuple | None, index: tuple, node: S.Node) -> tuple | None:
    if shape is None:
        return None
    if len(index) > len(shape):
        raise TypeProblem(f"too many indices for a value of shape {shape}", node.line, node.column)
    out = []
    for dim, idx in zip(shape, index, strict=False):
        if isinstance(idx, int):
            if not -dim <= idx < dim:
                raise TypeProblem(
                    f"index {idx} is out of range for a dimension of size {dim}",
                    node.line,
                    node.column,
                )
        else:
            out.append(len(range(*idx.indices(dim))))
    return tuple(out) + tuple(shape[len(index) :])


class Checker:
    """Type-checks syntax trees into IR nodes for one model."""

    def __init__(self, builder: Builder, dt: float):
        self.b = builder
        self.dt = dt

    # ----------------------------------------------------------------------------------- entry
    def boolean(self, tree: S.Node, scope: Scope) -> Node:
        out = self._expr(tree, scope, seconds=False)
        if out.type != BOOL:
            raise TypeProblem(
                "expected a constraint (a comparison, an Allen relation or a "
                "trajectory), got a value",
                tree.line,
                tree.column,
            )
        return out

    def number(self, tree: S.Node, scope: Scope) -> Node:
        return self._value(self._expr(tree, scope, seconds=False), tree)

    # ----------------------------------------------------------------------------------- walk
    def _expr(self, t: S.Node, scope: Scope, seconds: bool) -> Node:
        b = self.b
        if isinstance(t, S.Logic):
            left = self._expr(t.left, scope, seconds)
            right = self._expr(t.right, scope, seconds)
            for side, sub in ((left, t.left), (right, t.right)):
                if side.type != BOOL:
                    raise TypeProblem(
                        f"{t.op.upper()} needs constraints on both sides, got a value",
                        sub.line,
                        sub.column,
                    )
            return b.node((t.op,), BOOL, None, (left, right))
        if isinstance(t, S.Not):
            inner = self._expr(t.operand, scope, seconds)
            if inner.type != BOOL:
                raise TypeProblem("NOT needs a constraint, got a value", t.line, t.column)
            return b.node(("not",), BOOL, None, (inner,))
        if isinstance(t, S.Compare):
            secs = self._comparison_unit(t, scope)
            left = _as_value(b, self._expr(t.left, scope, secs))
            right = _as_value(b, self._expr(t.right, scope, secs))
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
            return b.node(("cmp", t.op), BOOL, None, (left, right))
        if isinstance(t, S.Allen):
            self._require_constraint(t, scope)
            s1, e1 = self._interval_points(t.left, t, scope, seconds=False)
            s2, e2 = self._interval_points(t.right, t, scope, seconds=False)
            return b.node(("allen", t.relation), BOOL, None, (s1, e1, s2, e2))
        if isinstance(t, S.Trajectory):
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
                    f"{t.instance!r} is not a FUZZY:: trajectory observation; "
                    "Arc and Fuzzy need one",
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
            fuzzy = (
                tuple(tuple((bd.op, bd.value) for bd in fb) for fb in t.fuzzy) if t.fuzzy else None
            )
            return b.node(("trajectory", target, scope.trajectory_step, arc, fuzzy), BOOL)
        if isinstance(t, S.Num):
            if t.unit in ("s", "ms"):
                if not seconds:
                    raise TypeProblem(
                        f"a number in {t.unit} needs a time (Start, End or "
                        "Duration) in the same comparison",
                        t.line,
                        t.column,
                    )
                return b.const(t.value / 1000.0 if t.unit == "ms" else t.value)
            if t.unit == "steps" and seconds:
                raise TypeProblem("this comparison mixes steps and seconds", t.line, t.column)
            return b.const(t.value)
        if isinstance(t, S.Neg):
            inner = self._expr(t.operand, scope, seconds)
            inner = self._value(inner, t.operand)
            if inner.op == "const":
                return b.const(-inner.key[1])
            return b.node(("neg",), NUM, inner.shape, (inner,))
        if isinstance(t, S.BinOp):
            left = self._expr(t.left, scope, seconds)
            right = self._expr(t.right, scope, seconds)
            left, right = self._value(left, t.left), self._value(right, t.right)
            if left.op == "const" and right.op == "const":
                x, y = left.key[1], right.key[1]
                if t.op == "/" and y == 0:
                    raise TypeProblem("division by zero", t.right.line, t.right.column)
                return b.const({"+": x + y, "-": x - y, "*": x * y, "/": x / y if y else 0}[t.op])
            shape = _broadcast(left.shape, right.shape, t)
            return b.node(("arith", t.op), NUM, shape, (left, right))
        if isinstance(t, S.Vector):
            items = [self._value(self._expr(i, scope, seconds), i) for i in t.items]
            for node, sub in zip(items, t.items, strict=True):
                if node.shape not in (None, ()):
                    raise TypeProblem("vector items must be scalars", sub.line, sub.column)
            return b.node(("vector",), NUM, (len(items),), tuple(items))
        if isinstance(t, S.Subscript):
            target = self._expr(t.target, scope, seconds)
            target = self._value(target, t.target)
            index = tuple((i.start, i.stop, i.step) if isinstance(i, slice) else i for i in t.index)
            shape = _index_shape(target.shape, t.index, t)
            return b.node(("index", index), NUM, shape, (target,))
        if isinstance(t, S.Name):
            return self._name(t, scope)
        if isinstance(t, S.Attr):
            return self._attribute(t, scope, seconds)
        if isinstance(t, S.Call):
            return self._call(t, scope, seconds)
        raise TypeProblem(f"unsupported expression {type(t).__name__}", t.line, t.column)

    # ----------------------------------------------------------------------------------- parts
    def _value(self, node: Node, tree: S.Node) -> Node:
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
                f"unknown instance {name!r}{_suggest(name, scope.instances)}; "
                f"declared: {', '.join(sorted(scope.instances)) or 'none'}",
                t.line,
                t.column,
            )
        return scope.instances[name]

    def _name(self, t: S.Name, scope: Scope) -> Node:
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
                f"unknown name {t.name!r}{_suggest(t.name, scope.instances)}; a "
                "constraint refers to instances (inst.Property)",
                t.line,
                t.column,
            )
        if t.name == "step":
            return b.node(("step",), NUM, ())
        if t.name == "t":
            return b.node(("time",), NUM, ())
        if scope.fields is not None and t.name not in scope.fields:
            raise TypeProblem(
                f"unknown field {t.name!r}{_suggest(t.name, scope.fields)}; the "
                f"model declares: {', '.join(sorted(scope.fields))}",
                t.line,
                t.column,
            )
        shape = scope.fields.get(t.name) if scope.fields is not None else None
        return b.node(("field", t.name), NUM, shape)

    def _attribute(self, t: S.Attr, scope: Scope, seconds: bool) -> Node:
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
                f"unknown property {t.attr!r} of observation {target!r}{_suggest(t.attr, props)}",
                t.line,
                t.column,
            )
        return self.b.node(("prop", target, t.attr), NUM, ())

    def _point(self, kind: str, element: str, which: str, seconds: bool, scope: Scope) -> Node:
        key = ("point", kind, element, which, seconds, scope.prev_intervals)
        return self.b.node(key, NUM, ())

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

    def _call(self, t: S.Call, scope: Scope, seconds: bool) -> Node:
        b = self.b
        name = _CANONICAL.get(t.func.lower(), t.func)
        if name == "Duration":
            if scope.kind != "constraint":
                self._require_constraint(t, scope)
            if len(t.args) == 1 and isinstance(t.args[0], S.Name):
                start, end = self._interval_points(t.args[0].name, t.args[0], scope, seconds)
            elif len(t.args) == 2:
                start, end = (self._expr(a, scope, seconds) for a in t.args)
                for node, sub in ((start, t.args[0]), (end, t.args[1])):
                    if node.op != "point":
                        raise TypeProblem(
                            "Duration(P, Q) takes two points (X.Start or X.End)",
                            sub.line,
                            sub.column,
                        )
            else:
                raise TypeProblem(
                    "Duration takes an interval instance, or two points", t.line, t.column
                )
            return b.node(("arith", "-"), NUM, (), (end, start))
        if name not in FUNCTIONS:
            raise TypeProblem(
                f"unknown function {name!r}{_suggest(name, FUNCTIONS)}", t.line, t.column
            )
        if name in ("lag", "first") and scope.kind != "property":
            raise TypeProblem(f"{name}() belongs in property expressions", t.line, t.column)
        if name == "lag":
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
            return b.node(("lag", int(t.args[1].value)), NUM, x.shape, (x,))
        args = [self._value(self._expr(a, scope, seconds), a) for a in t.args]
        shapes = [a.shape for a in args]
        arity = {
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
        }[name]
        if not arity[0] <= len(args) <= arity[1]:
            want = arity[0] if arity[0] == arity[1] else f"at least {arity[0]}"
            raise TypeProblem(
                f"{name}() takes {want} argument(s), got {len(args)}", t.line, t.column
            )
        if name == "isfinite":
            return b.node(("isfinite",), BOOL, None, tuple(args))
        if name in ("abs", "sqrt", "first"):
            shape = shapes[0]
        elif name == "norm" or (name in ("min", "max") and len(args) == 1):
            if shapes[0] == ():
                shape = ()
            else:
                shape = shapes[0][:-1] if shapes[0] is not None else None
        elif name in ("min", "max", "clip"):
            shape = shapes[0]
            for s in shapes[1:]:
                shape = _broadcast(shape, s, t)
        else:  # nearest, min_distance
            pts, p = shapes
            if pts is not None and len(pts) != 2:
                raise TypeProblem(
                    f"{name}(points, p) needs points of shape (K, D), got {pts}",
                    t.args[0].line,
                    t.args[0].column,
                )
            if pts is not None and p is not None and p != pts[1:]:
                raise TypeProblem(
                    f"{name}(points, p): p has shape {p}, the points' rows {pts[1:]}",
                    t.args[1].line,
                    t.args[1].column,
                )
            shape = (pts[1:] if pts is not None else None) if name == "nearest" else ()
        return b.node(("fn", name), NUM, shape, tuple(args))
