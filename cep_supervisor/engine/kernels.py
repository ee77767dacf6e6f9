"""The numpy executor's kernels: IR nodes as numpy functions over a batch of environments.

A numeric node becomes `f(ctx) -> array` with a leading batch dimension; a constraint node
becomes two kernels, one for "known true" and one for "known false" (Kleene logic as two masks:
NaN makes every comparison false, so unknown is simply neither). Each kernel computes only what
its consumer asks for: a condition with only a reward never computes its "false" mask. Nodes used
more than once are evaluated once per tick through the tick's cache. Each IR node class has its
builder method, found through a table; kernels see the tick only through `TickContext`.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from ..lang import ir

NAN = np.nan
_count = np.count_nonzero  # batch-wide "any"/"all" tests

_CMP_T = {
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
    "==": np.equal,
}
_CMP_F = {
    "<": np.greater_equal,
    "<=": np.greater,
    ">": np.less_equal,
    ">=": np.less,
    "!=": np.equal,
}


class EvaluationError(Exception):
    """Data that the model cannot be evaluated on (e.g. a field of the wrong shape)."""


def _allen(rel: str, s1, e1, s2, e2):
    """Allen's relation `rel` on the half-open intervals [s1,e1) and [s2,e2)
    (docs/language.md)."""
    if rel == "before":
        return e1 < s2
    if rel == "after":
        return e2 < s1
    if rel == "meets":
        return e1 == s2
    if rel == "met-by":
        return e2 == s1
    if rel == "overlaps":
        return (s1 < s2) & (s2 < e1) & (e1 < e2)
    if rel == "overlapped-by":
        return (s2 < s1) & (s1 < e2) & (e2 < e1)
    if rel == "starts":
        return (s1 == s2) & (e1 < e2)
    if rel == "started-by":
        return (s1 == s2) & (e2 < e1)
    if rel == "during":
        return (s2 < s1) & (e1 < e2)
    if rel == "contains":
        return (s1 < s2) & (e2 < e1)
    if rel == "finishes":
        return (s2 < s1) & (e1 == e2)
    if rel == "finished-by":
        return (s1 < s2) & (e1 == e2)
    if rel == "equals":
        return (s1 == s2) & (e1 == e2)
    raise ValueError(rel)


def _expand(a: np.ndarray, ndim: int) -> np.ndarray:
    """Insert axes after the batch axis so that `a` broadcasts against an `ndim` array."""
    if a.ndim >= ndim or a.ndim == 0:
        return a
    return a.reshape(a.shape[:1] + (1,) * (ndim - a.ndim) + a.shape[1:])


def _nearest_index(points: np.ndarray, p: np.ndarray, name: str = "nearest"):
    """(rows, the row index of the point nearest to p, its squared distance, the points):
    NaN rows are skipped, and a field that is nil in every sample (a NaN column, before its
    shape is known) is missing, with no point nearest."""
    n = len(p)
    if (p.ndim == 1 and np.isnan(p).all()) or (points.ndim == 1 and np.isnan(points).all()):
        if points.ndim != 3 and p.ndim != 2:  # both nil, no dimension known: no point
            return np.arange(n), np.zeros(n, dtype=np.intp), np.full(n, np.inf), np.full(n, NAN)
        d = points.shape[2] if points.ndim == 3 else p.shape[1]
        p = np.full((n, d), NAN) if p.ndim == 1 else p
        points = np.full((n, 1, d), NAN) if points.ndim == 1 else points
    if points.ndim != 3 or p.ndim != 2 or points.shape[2] != p.shape[1]:
        raise EvaluationError(
            f"{name}(points, p) needs points of shape [k, d] and p of shape [d] in each "
            f"sample, got {list(points.shape[1:])} and {list(p.shape[1:])}"
        )
    if points.shape[1] == 0:  # no points: none nearest
        points = np.full((n, 1, points.shape[2]), NAN)
    diff = points - p[:, None, :]
    d2 = np.einsum("nkd,nkd->nk", diff, diff)
    d2[np.isnan(d2)] = np.inf
    idx = np.argmin(d2, axis=1)
    rows = np.arange(len(idx))
    return rows, idx, d2[rows, idx], points


def _nearest(found):
    rows, idx, best, points = found
    if points.ndim == 1:  # no dimension known (both operands nil): missing
        return points
    row = points[rows, idx]
    row[np.isinf(best)] = NAN
    return row


def _min_distance(found):
    out = np.sqrt(found[2])
    out[np.isinf(out)] = NAN
    return out


def _reduce(func, x):
    return x if x.ndim == 1 else func(x, axis=-1)


_FUNCS = {
    "abs": np.abs,
    "sqrt": lambda x: np.sqrt(np.where(x >= 0, x, NAN)),
    "norm": lambda x: np.abs(x) if x.ndim == 1 else np.sqrt(np.sum(x * x, axis=-1)),
    "clip": lambda x, lo, hi: np.clip(x, lo, hi),
}


class NumpyKernels:
    """Builds and keeps the kernels of one plan's nodes; `cached` nodes go through the tick's
    cache (`TickContext.cache`), one slot each."""

    def __init__(self, plan):
        self.plan = plan
        self.props = plan.properties  # (observation, property) -> expression node
        self.intervals = {(el.kind, el.name): el.slots for el in plan.elements}
        self.history_slots = {id(h.node): h.slot for h in plan.histories}
        self.refs: Counter = Counter()
        self._count(plan.roots)
        self.n_cache = 0
        self._num: dict[int, object] = {}
        self._truth: dict[tuple[int, str], object] = {}
        self._nearest: dict[tuple, object] = {}  # nearest()/min_distance() of the same operands
        self._num_table = {
            ir.Const: self._const,
            ir.Field: self._field,
            ir.StepCount: lambda node: lambda ctx: ctx.step,
            ir.Time: lambda node: lambda ctx: ctx.t,
            ir.Prop: self._prop,
            ir.ObserverProp: self._observer,
            ir.Point: self._point,
            ir.Neg: self._neg,
            ir.Arith: self._arith,
            ir.Vector: self._vector,
            ir.Index: self._index,
            ir.TruthValue: self._truth_value,
            ir.Call: self._call,
            ir.First: self._first,
            ir.Lag: self._lag,
        }
        self._truth_table = {
            ir.Not: self._not,
            ir.Logic: self._logic,
            ir.Compare: self._compare,
            ir.IsFinite: self._isfinite,
            ir.Allen: self._allen,
            ir.Trajectory: self._trajectory,
        }

    def _count(self, roots) -> None:
        seen = set()
        stack = list(roots)
        while stack:
            node = stack.pop()
            self.refs[id(node)] += 1
            if id(node) in seen:
                continue
            seen.add(id(node))
            children = list(node.children)
            if isinstance(node, ir.Prop):
                children.append(self.props[(node.observation, node.prop)])
            stack.extend(children)

    def _cache(self, fn):
        slot = self.n_cache
        self.n_cache += 1

        def cached(ctx):
            value = ctx.cache[slot]
            if value is None:
                value = ctx.cache[slot] = fn(ctx)
            return value

        return cached

    # ------------------------------------------------------------------------------ numbers
    def num(self, node: ir.Node):
        """The kernel of a value: ctx -> (n, ...) array (a constant: a Python float)."""
        fn = self._num.get(id(node))
        if fn is None:
            fn = self._num_table[type(node)](node)
            if isinstance(node, ir.Call) and all(isinstance(c, ir.Const) for c in node.children):
                inner = fn  # e.g. min(1, 2): a scalar; every non-constant value is a batch array

                def fn(ctx, inner=inner):
                    return np.full(ctx.n, inner(ctx), dtype=np.float64)

            if isinstance(node, _ALWAYS_CACHED) or (
                self.refs[id(node)] > 1 and not isinstance(node, ir.Const)
            ):  # histories must run once a tick; the others are read by many
                fn = self._cache(fn)
            self._num[id(node)] = fn
        return fn

    @staticmethod
    def _const(node: ir.Const):
        value = node.value
        return lambda ctx: value

    @staticmethod
    def _field(node: ir.Field):
        name = node.name
        return lambda ctx: ctx.field(name)

    def _prop(self, node: ir.Prop):
        obs, prop = node.observation, node.prop
        source = self.props[(obs, prop)]
        expr = self.num(source)
        if isinstance(source, ir.Const):
            value = source.value

            def const_prop(ctx):
                mask = ctx.unknown.get(obs)
                full = np.full(ctx.n, value)
                return full if mask is None else full + mask

            return const_prop
        if source.shape == ():  # a scalar per sample, known at compile time

            def scalar_prop(ctx):
                mask = ctx.unknown.get(obs)
                return expr(ctx) if mask is None else expr(ctx) + mask

            return scalar_prop

        def prop_value(ctx):
            value = expr(ctx)
            if value.shape != (ctx.n,):
                raise EvaluationError(
                    f"property {obs}.{prop} evaluated to shape {value.shape[1:]}, not a scalar"
                )
            mask = ctx.unknown.get(obs)
            return value if mask is None else value + mask

        return prop_value

    @staticmethod
    def _observer(node: ir.ObserverProp):
        obs, prop = node.observation, node.prop
        return lambda ctx: np.asarray(ctx.observed(obs)[prop], dtype=np.float64)

    def _point(self, node: ir.Point):
        slots = self.intervals[(node.kind, node.element)]
        which, seconds, previous = node.which, node.seconds, node.previous
        return lambda ctx: ctx.point(slots, which, seconds, previous)

    def _neg(self, node: ir.Neg):
        a = self.num(node.children[0])
        return lambda ctx: -a(ctx)

    def _arith(self, node: ir.Arith):
        a, b = (self.num(c) for c in node.children)
        sym = node.op
        divisor = node.children[1]
        safe_div = isinstance(divisor, ir.Const) and divisor.value != 0
        ufunc = {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide}[sym]

        def arith(ctx):
            x, y = a(ctx), b(ctx)
            if isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.ndim != y.ndim:
                x, y = _expand(x, y.ndim), _expand(y, x.ndim)
            if sym == "/" and not safe_div:
                y = np.where(np.equal(y, 0), NAN, y)
            return ufunc(x, y)

        return arith

    def _vector(self, node: ir.Vector):
        items = [self.num(c) for c in node.children]

        def vector(ctx):
            cols = [np.broadcast_to(np.asarray(f(ctx), dtype=np.float64), (ctx.n,)) for f in items]
            return np.stack(cols, axis=1)

        return vector

    def _index(self, node: ir.Index):
        a = self.num(node.children[0])
        given = node.index
        index = (slice(None),) + tuple(slice(*i) if isinstance(i, tuple) else i for i in given)

        def subscript(ctx):
            x = a(ctx)
            try:
                return x[index]
            except (IndexError, TypeError) as exc:
                if x.ndim == 1 and np.isnan(x).all():
                    return x  # nil in every sample, its shape not known yet: missing
                raise EvaluationError(
                    f"cannot index a value of shape {np.shape(x)[1:]} with {given}: {exc}"
                ) from None

        return subscript

    def _truth_value(self, node: ir.TruthValue):  # isfinite(x) as a value: 1 or 0
        known = self.truth(node.children[0], "T")
        return lambda ctx: known(ctx).astype(np.float64)

    def _first(self, node: ir.First):
        slot = self.history_slots[id(node)]
        x = self.num(node.children[0])
        return lambda ctx: ctx.first(slot, x(ctx))

    def _lag(self, node: ir.Lag):
        slot, k = self.history_slots[id(node)], node.k
        x = self.num(node.children[0])
        return lambda ctx: ctx.lag(slot, k, x(ctx))

    def _call(self, node: ir.Call):
        name = node.func
        args = [self.num(c) for c in node.children]
        if name in ("min", "max"):
            func = np.minimum if name == "min" else np.maximum
            reduce = np.min if name == "min" else np.max
            if len(args) == 1:
                (x,) = args
                return lambda ctx: _reduce(reduce, x(ctx))

            def minmax(ctx):
                out = args[0](ctx)
                for f in args[1:]:
                    y = f(ctx)
                    if isinstance(out, np.ndarray) and isinstance(y, np.ndarray):
                        out, y = _expand(out, y.ndim), _expand(y, out.ndim)
                    out = func(out, y)
                return out

            return minmax
        if name in ("nearest", "min_distance"):
            points, p = args
            key = ("nearest",) + tuple(id(c) for c in node.children)
            found = self._nearest.get(key)
            if found is None:
                found = self._nearest[key] = self._cache(
                    lambda ctx: _nearest_index(points(ctx), p(ctx), name)
                )
            if name == "nearest":
                return lambda ctx: _nearest(found(ctx))
            return lambda ctx: _min_distance(found(ctx))
        func = _FUNCS[name]
        if len(args) == 1:
            (x,) = args
            return lambda ctx: func(x(ctx))
        return lambda ctx: func(*(f(ctx) for f in args))

    # ------------------------------------------------------------------------------ truth
    def truth(self, node: ir.Node, which: str):
        """The kernel of the mask where `node` is known true (which="T") or known false
        ("F")."""
        key = (id(node), which)
        fn = self._truth.get(key)
        if fn is None:
            fn = self._truth_table[type(node)](node, which)
            if self.refs[id(node)] > 1:
                fn = self._cache(fn)
            self._truth[key] = fn
        return fn

    def _not(self, node: ir.Not, which: str):
        return self.truth(node.children[0], "F" if which == "T" else "T")

    def _logic(self, node: ir.Logic, which: str):
        a, b = (self.truth(c, which) for c in node.children)
        conj = (node.op == "and") == (which == "T")
        # short-circuit across the whole batch: the right side is skipped where it cannot
        # change the result (cheap at any N, a large saving at small N)
        if conj:

            def conj_kernel(ctx):
                x = a(ctx)
                return x & b(ctx) if _count(x) else x

            return conj_kernel

        def disj_kernel(ctx):
            x = a(ctx)
            return x | b(ctx) if _count(x) != ctx.n else x

        return disj_kernel

    def _compare(self, node: ir.Compare, which: str):
        """A comparison's mask; every non-constant value is an array with a batch dimension."""
        left, right = node.children
        table = _CMP_T if which == "T" else _CMP_F
        ufunc = table.get(node.op)
        if ufunc is None:  # == known false, != known true: strictly < or > (NaN: neither)

            def ufunc(x, y):
                return np.less(x, y) | np.greater(x, y)

        if isinstance(left, ir.Const) and isinstance(right, ir.Const):
            value = bool(ufunc(left.value, right.value))
            return lambda ctx: np.full(ctx.n, value)
        if isinstance(right, ir.Const):
            a, c = self.num(left), right.value
            return lambda ctx: ufunc(a(ctx), c)
        if isinstance(left, ir.Const):
            c, b = left.value, self.num(right)
            return lambda ctx: ufunc(c, b(ctx))
        a, b = self.num(left), self.num(right)
        return lambda ctx: ufunc(a(ctx), b(ctx))

    def _isfinite(self, node: ir.IsFinite, which: str):
        a = self.num(node.children[0])

        def finite(ctx):
            x = np.isfinite(a(ctx))
            if not isinstance(x, np.ndarray):
                x = np.full(ctx.n, x)
            while x.ndim > 1:
                x = x.all(axis=-1)
            return x if which == "T" else ~x

        return finite

    def _allen(self, node: ir.Allen, which: str):
        rel = node.relation
        s1, e1, s2, e2 = (self.num(c) for c in node.children)

        def allen(ctx):
            a1, b1, a2, b2 = s1(ctx), e1(ctx), s2(ctx), e2(ctx)
            holds = _allen(rel, a1, b1, a2, b2)
            if which == "T":
                return holds
            return ~holds & ~np.isnan(a1) & ~np.isnan(a2)

        return allen

    @staticmethod
    def _trajectory(node: ir.Trajectory, which: str):
        side = 0 if which == "T" else 1
        return lambda ctx: ctx.trajectory(node)[side]


# nodes whose kernels always go through the tick's cache: the histories must run once a tick,
# and these are read by many kernels
_ALWAYS_CACHED = (ir.Lag, ir.First, ir.Prop, ir.Point, ir.ObserverProp, ir.Field)
