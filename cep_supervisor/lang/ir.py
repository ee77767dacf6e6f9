"""The typed intermediate representation of constraints and property expressions.

One small frozen class per kind of node; the type checker (`checker.py`) builds them from
syntax trees, and each executor dispatches on the class (a table per executor, never a chain
of string tests). Nodes are interned by structure (`Builder`), so a subexpression written twice
anywhere in a model is one node and is evaluated once per tick.

A node's `type` is NUM (a value per sample) or BOOL (a constraint: known true, known false or
unknown); `shape` is the per-sample shape of a value where it is known at compile time.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

NUM, BOOL = "num", "bool"


@dataclass(frozen=True, eq=False, kw_only=True)
class Node:
    """A node of the IR. Identity is by object: the `Builder` hands out one object per
    structure."""

    children: tuple[Node, ...] = ()
    shape: tuple | None = None  # per-sample shape of a value; None where not known statically
    type: ClassVar[str] = NUM

    def params(self) -> tuple:
        """What distinguishes this node from another of its class with the same children."""
        return tuple(
            getattr(self, f.name) for f in fields(self) if f.name not in ("children", "shape")
        )

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"<{type(self).__name__} {self.params()!r}>"


# ------------------------------------------------------------------------------------- values
@dataclass(frozen=True, eq=False, kw_only=True)
class Const(Node):
    value: float


@dataclass(frozen=True, eq=False, kw_only=True)
class Field(Node):
    """A field of the sample (`tcp`, `keypoints`, ...)."""

    name: str


@dataclass(frozen=True, eq=False, kw_only=True)
class StepCount(Node):
    """The sample's `step`."""


@dataclass(frozen=True, eq=False, kw_only=True)
class Time(Node):
    """The sample's timestamp `t` (or step x dt)."""


@dataclass(frozen=True, eq=False, kw_only=True)
class Prop(Node):
    """A property of an observation (`r.Displacement`): its expression, unknown while the
    observation is absent or pending."""

    observation: str
    prop: str


@dataclass(frozen=True, eq=False, kw_only=True)
class ObserverProp(Node):
    """A property a Python observer computes."""

    observation: str
    prop: str


@dataclass(frozen=True, eq=False, kw_only=True)
class Point(Node):
    """The Start or End of a step's or situation's interval, in ticks or seconds, as of this
    tick or (`previous`) as of the end of the previous tick."""

    kind: str  # "step" | "situation"
    element: str
    which: str  # "start" | "end"
    seconds: bool
    previous: bool


@dataclass(frozen=True, eq=False, kw_only=True)
class Neg(Node):
    pass


@dataclass(frozen=True, eq=False, kw_only=True)
class Arith(Node):
    op: str  # + - * /


@dataclass(frozen=True, eq=False, kw_only=True)
class Vector(Node):
    pass


@dataclass(frozen=True, eq=False, kw_only=True)
class Index(Node):
    index: tuple  # per dimension: an int, or (start, stop, step) of a slice


@dataclass(frozen=True, eq=False, kw_only=True)
class TruthValue(Node):
    """A constraint where a value is needed: 1 where known true, else 0 (isfinite(x))."""


@dataclass(frozen=True, eq=False, kw_only=True)
class Call(Node):
    """A stateless function: abs sqrt norm min max clip nearest min_distance."""

    func: str


@dataclass(frozen=True, eq=False, kw_only=True)
class First(Node):
    """x at the episode's first tick: a history that must see every tick."""


@dataclass(frozen=True, eq=False, kw_only=True)
class Lag(Node):
    """x k ticks ago in this episode (unknown before): a history that must see every tick."""

    k: int


# -------------------------------------------------------------------------------- constraints
@dataclass(frozen=True, eq=False, kw_only=True)
class Logic(Node):
    op: str  # "and" | "or" (Kleene)
    type: ClassVar[str] = BOOL


@dataclass(frozen=True, eq=False, kw_only=True)
class Not(Node):
    type: ClassVar[str] = BOOL


@dataclass(frozen=True, eq=False, kw_only=True)
class Compare(Node):
    op: str  # < <= > >= == !=
    type: ClassVar[str] = BOOL


@dataclass(frozen=True, eq=False, kw_only=True)
class IsFinite(Node):
    type: ClassVar[str] = BOOL


@dataclass(frozen=True, eq=False, kw_only=True)
class Allen(Node):
    """An Allen relation; children: start and end of the left, then of the right interval."""

    relation: str
    type: ClassVar[str] = BOOL


@dataclass(frozen=True, eq=False, kw_only=True)
class Trajectory(Node):
    """`Arc(...)` and/or `Fuzzy(...)` of a FUZZY observation's path during a step."""

    observation: str
    step: str
    arc: tuple | None  # three (op, bound) pairs: angle, radius, length
    fuzzy: tuple | None  # 26 tuples of one or two (op, bound) pairs
    type: ClassVar[str] = BOOL


HISTORIES = (First, Lag)  # the nodes that keep per-episode state and must run every tick


class Builder:
    """Creates interned nodes; one builder per model."""

    def __init__(self) -> None:
        self._nodes: dict[tuple, Node] = {}

    def make(self, cls: type[Node], children: tuple = (), shape=None, **params) -> Node:
        ident = (cls, tuple(params.items()), tuple(id(c) for c in children))
        found = self._nodes.get(ident)
        if found is None:
            found = self._nodes[ident] = cls(children=tuple(children), shape=shape, **params)
        return found

    def const(self, value: float) -> Const:
        return self.make(Const, shape=(), value=float(value))


def walk(roots) -> list[Node]:
    """Every node reachable from `roots` once, children before their parents."""
    seen: set[int] = set()
    out: list[Node] = []
    stack = [(node, False) for node in reversed(list(roots))]
    while stack:
        node, expanded = stack.pop()
        if expanded:
            out.append(node)
            continue
        if id(node) in seen:
            continue
        seen.add(id(node))
        stack.append((node, True))
        stack.extend((c, False) for c in reversed(node.children))
    return out
