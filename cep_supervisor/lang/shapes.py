"""The shape rules of the expression language (docs/language.md, "Shapes"): what shape an
operation's value has per sample, given its operands' shapes, or why it has none. The
checker applies them to a model's expressions with the declared field shapes (None: not
known before the data), and the compiled executor's generator with the shapes the data
fixed, so that both say the same.
"""

from __future__ import annotations


class ShapeError(ValueError):
    """Operands whose shapes the operation cannot take; `arg` is the operand at fault, where
    one is (None: the operation as a whole)."""

    def __init__(self, message: str, arg: int | None = None):
        super().__init__(message)
        self.arg = arg


def broadcast(a: tuple | None, b: tuple | None) -> tuple | None:
    """numpy's broadcasting of two shapes (None: not known)."""
    if a is None or b is None:
        return None
    out = []
    for x, y in zip(
        reversed((1,) * (len(b) - len(a)) + a), reversed((1,) * (len(a) - len(b)) + b), strict=True
    ):
        if x != y and 1 not in (x, y):
            raise ShapeError(f"shapes {a} and {b} do not broadcast")
        out.append(max(x, y))
    return tuple(reversed(out))


def index_shape(shape: tuple | None, index: tuple) -> tuple | None:
    """The shape of `value[index]`: an index an int or a (start, stop, step) slice."""
    if shape is None:
        return None
    if len(index) > len(shape):
        raise ShapeError(f"too many indices for a value of shape {shape}")
    out = []
    for dim, idx in zip(shape, index, strict=False):
        if isinstance(idx, int):
            if not -dim <= idx < dim:
                raise ShapeError(f"index {idx} is out of range for a dimension of size {dim}")
        else:
            out.append(len(range(*slice(*idx).indices(dim))))
    return tuple(out) + tuple(shape[len(index) :])


def call_shape(name: str, shapes: list) -> tuple | None:
    """The shape of a function's value (`abs`, `sqrt`, `norm`, `min`, `max`, `clip`,
    `nearest`, `min_distance`) from its arguments' shapes."""
    if name in ("abs", "sqrt", "first"):
        return shapes[0]
    if name == "norm" or (name in ("min", "max") and len(shapes) == 1):
        if shapes[0] == ():
            return ()
        return shapes[0][:-1] if shapes[0] is not None else None
    if name in ("min", "max", "clip"):
        shape = shapes[0]
        for s in shapes[1:]:
            shape = broadcast(shape, s)
        return shape
    if name in ("nearest", "min_distance"):
        pts, p = shapes
        if pts is not None and len(pts) != 2:
            raise ShapeError(f"{name}(points, p) needs points of shape (K, D), got {pts}", 0)
        if pts is not None and p is not None and p != pts[1:]:
            raise ShapeError(f"{name}(points, p): p has shape {p}, the points' rows {pts[1:]}", 1)
        if name == "min_distance":
            return ()
        return pts[1:] if pts is not None else p  # a row of the points: p's shape
    raise ShapeError(f"no shape rule for {name}()")
