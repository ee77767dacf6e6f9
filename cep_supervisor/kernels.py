"""Compile IR nodes into numpy kernels over a batch of environments.

A numeric node becomes `f(ctx) -> array` with a leading batch dimension; a constraint node
becomes two kernels, one for "known true" and one for "known false" (Kleene logic as two masks:
NaN makes every comparison false, so unknown is simply neither). Each kernel computes only what
its consumer asks for: a condition with only a reward never computes its "false" mask. Nodes used
more than once are evaluated once per tick through the tick's cache.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from . import ir

try:  # numpy >= 2
    from numpy._core.multiarray import count_nonzero
except ImportError:  # pragma: no cover
    count_nonzero = np.count_nonzero

NAN = np.nan
_count = count_nonzero  # batch-wide "any"/"all" tests; the C function, without dispatch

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
    """Allen's relation `rel` on the half-open intervals [s1,e1) and [s2,e2) (SPEC 4.2)."""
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


class Compiler:
    """Builds kernels for a set of root nodes; `cached` nodes go through the tick cache."""

    def __init__(self, roots: list[ir.Node], props: dict[tuple[str, str], ir.Node]):
        self.props = props  # (observation, property) -> expression node
        self.refs: Counter = Counter()
        self._count(roots)
        self.slots: dict[tuple, int] = {}
        self._num: dict[int, object] = {}
        self._truth: dict[tuple[int, str], object] = {}
        self.stateful: list[ir.Node] = []  # lag/first nodes: they must see every tick
        self.trajectories: set[tuple[str, str]] = set()  # (FUZZY observation, step) paths kept
        self.uses_previous_intervals = False  # level II refers to STEPS::/SITUATIONS::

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
            if node.op == "prop":
                children.append(self.props[node.key[1:]])
            stack.extend(children)

    def _slot(self, key: tuple) -> int:
        if key not in self.slots:
            self.slots[key] = len(self.slots)
        return self.slots[key]

    def _cache(self, key: tuple, fn):
        slot = self._slot(key)

        def cached(ctx):
            value = ctx.cache[slot]
            if value is None:
                value = ctx.cache[slot] = fn(ctx)
            return value

        return cached

    # ------------------------------------------------------------------------------ numbers
    def num(self, node: ir.Node):
        fn = self._num.get(id(node))
        if fn is None:
            fn = self._build_num(node)
            if node.op == "fn" and all(c.op == "const" for c in node.children):
                inner = fn  # e.g. min(1, 2): a scalar; every non-constant value is a batch array

                def fn(ctx, inner=inner):
                    return np.full(ctx.n, inner(ctx), dtype=np.float64)

            stateful = node.op == "lag" or node.key == ("fn", "first")  # must run once a tick
            if (
                stateful
                or node.op in ("prop", "point", "observer", "field")
                or (self.refs[id(node)] > 1 and node.op != "const")
            ):
                fn = self._cache(("num", id(node)), fn)
            self._num[id(node)] = fn
        return fn

    def _build_num(self, node: ir.Node):
        op, key = node.op, node.key
        if op == "const":
            value = key[1]
            return lambda ctx: value
        if op == "field":
            name = key[1]
            return lambda ctx: ctx.field(name)
        if op == "step":
            return lambda ctx: ctx.step
        if op == "time":
            return lambda ctx: ctx.t
        if op == "prop":
            obs, prop = key[1], key[2]
            expr = self.num(self.props[(obs, prop)])

            source = self.props[(obs, prop)]
            if source.op == "const":
                value = source.key[1]

                def const_prop(ctx):
                    mask = ctx.unknown_mask.get(obs)
                    full = np.full(ctx.n, value)
                    return full if mask is None else full + mask

                return const_prop
            if source.shape == ():  # a scalar per sample, known at compile time

                def scalar_prop(ctx):
                    mask = ctx.unknown_mask.get(obs)
                    return expr(ctx) if mask is None else expr(ctx) + mask

                return scalar_prop

            def prop_value(ctx):
                value = expr(ctx)
                if value.shape != (ctx.n,):
                    raise EvaluationError(
                        f"property {obs}.{prop} evaluated to shape {value.shape[1:]}, not a scalar"
                    )
                mask = ctx.unknown_mask.get(obs)
                return value if mask is None else value + mask

            return prop_value
        if op == "observer":
            obs, prop = key[1], key[2]
            return lambda ctx: np.asarray(ctx.observer_values(obs)[prop], dtype=np.float64)
        if op == "point":
            _, kind, element, which, seconds, prev = key
            self.uses_previous_intervals |= prev
            return lambda ctx: ctx.point(kind, element, which, seconds, prev)
        if op == "neg":
            (a,) = (self.num(c) for c in node.children)
            return lambda ctx: -a(ctx)
        if op == "arith":
            a, b = (self.num(c) for c in node.children)
            sym = key[1]
            divisor = node.children[1]
            safe_div = divisor.op == "const" and divisor.key[1] != 0
            ufunc = {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide}[sym]

            def arith(ctx):
                x, y = a(ctx), b(ctx)
                if isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.ndim != y.ndim:
                    x, y = _expand(x, y.ndim), _expand(y, x.ndim)
                if sym == "/" and not safe_div:
                    y = np.where(np.equal(y, 0), NAN, y)
                return ufunc(x, y)

            return arith
        if op == "vector":
            items = [self.num(c) for c in node.children]

            def vector(ctx):
                cols = [
                    np.broadcast_to(np.asarray(f(ctx), dtype=np.float64), (ctx.n,)) for f in items
                ]
                return np.stack(cols, axis=1)

            return vector
        if op == "index":
            (a,) = (self.num(c) for c in node.children)
            index = (slice(None),) + tuple(slice(*i) if isinstance(i, tuple) else i for i in key[1])

            def subscript(ctx):
                x = a(ctx)
                try:
                    return x[index]
                except (IndexError, TypeError) as exc:
                    if x.ndim == 1 and np.isnan(x).all():
                        return x  # nil in every sample, its shape not known yet: missing
                    raise EvaluationError(
                        f"cannot index a value of shape {np.shape(x)[1:]} with {key[1]}: {exc}"
                    ) from None

            return subscript
        if op == "truth_value":  # isfinite(x) as a value: 1 or 0
            known = self.truth(node.children[0], "T")
            return lambda ctx: known(ctx).astype(np.float64)
        if op == "fn":
            name = key[1]
            args = [self.num(c) for c in node.children]
            if name == "first":
                self.stateful.append(node)
                slot = f"first:{len(self.stateful)}"
                (x,) = args
                return lambda ctx: ctx.first(slot, x(ctx))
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
                found = self._cache(
                    ("nearest",) + tuple(id(c) for c in node.children),
                    lambda ctx: _nearest_index(points(ctx), p(ctx), name),
                )
                if name == "nearest":
                    return lambda ctx: _nearest(found(ctx))
                return lambda ctx: _min_distance(found(ctx))
            func = _FUNCS[name]
            if len(args) == 1:
                (x,) = args
                return lambda ctx: func(x(ctx))
            return lambda ctx: func(*(f(ctx) for f in args))
        if op == "lag":
            self.stateful.append(node)
            (x,) = (self.num(c) for c in node.children)
            slot, k = f"lag:{len(self.stateful)}", key[1]
            return lambda ctx: ctx.lag(slot, k, x(ctx))
        raise NotImplementedError(op)

    # ------------------------------------------------------------------------------ truth
    def truth(self, node: ir.Node, which: str):
        """Kernel for the mask where `node` is known true (which="T") or known false ("F")."""
        key = (id(node), which)
        fn = self._truth.get(key)
        if fn is None:
            fn = self._build_truth(node, which)
            if self.refs[id(node)] > 1:
                fn = self._cache(("truth",) + key, fn)
            self._truth[key] = fn
        return fn

    def _compare(self, node: ir.Node, which: str):
        """A comparison's mask; every non-constant value is an array with a batch dimension."""
        sym = node.key[1]
        left, right = node.children
        table = _CMP_T if which == "T" else _CMP_F
        ufunc = table.get(sym)
        if ufunc is None:  # == known false, != known true: strictly < or > (NaN: neither)

            def ufunc(x, y):
                return np.less(x, y) | np.greater(x, y)

        if left.op == "const" and right.op == "const":
            value = bool(ufunc(left.key[1], right.key[1]))
            return lambda ctx: np.full(ctx.n, value)
        if right.op == "const":
            a, c = self.num(left), right.key[1]
            return lambda ctx: ufunc(a(ctx), c)
        if left.op == "const":
            c, b = left.key[1], self.num(right)
            return lambda ctx: ufunc(c, b(ctx))
        a, b = self.num(left), self.num(right)
        return lambda ctx: ufunc(a(ctx), b(ctx))

    def _build_truth(self, node: ir.Node, which: str):
        op = node.op
        if op == "not":
            return self.truth(node.children[0], "F" if which == "T" else "T")
        if op in ("and", "or"):
            a, b = (self.truth(c, which) for c in node.children)
            conj = (op == "and") == (which == "T")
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
        if op == "cmp":
            return self._compare(node, which)
        if op == "isfinite":
            (a,) = (self.num(c) for c in node.children)

            def finite(ctx):
                x = np.isfinite(a(ctx))
                if not isinstance(x, np.ndarray):
                    x = np.full(ctx.n, x)
                while x.ndim > 1:
                    x = x.all(axis=-1)
                return x if which == "T" else ~x

            return finite
        if op == "allen":
            rel = node.key[1]
            s1, e1, s2, e2 = (self.num(c) for c in node.children)

            def allen(ctx):
                a1, b1, a2, b2 = s1(ctx), e1(ctx), s2(ctx), e2(ctx)
                holds = _allen(rel, a1, b1, a2, b2)
                if which == "T":
                    return holds
                return ~holds & ~np.isnan(a1) & ~np.isnan(a2)

            return allen
        if op == "trajectory":
            _, obs, step, arc, fuzzy = node.key
            self.trajectories.add((obs, step))
            side = 0 if which == "T" else 1
            return lambda ctx: ctx.trajectory(node, obs, step, arc, fuzzy)[side]
        raise NotImplementedError(op)
