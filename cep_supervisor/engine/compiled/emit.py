"""The compiled executor's generator, its emission: the lines of the generated tick, their
variables and scopes, and a numeric node's value in one row (`Value`): an expression per
element, computed once into variables where it is read more than once."""

from __future__ import annotations

import math
from contextlib import contextmanager
from itertools import product

import numpy as np

SMALL = 16  # vector values up to this many elements are kept in variables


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


class Emission:
    """The generator's lines (indented for the row loop), its variables and scopes."""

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

    def _materialise(self, value: Value) -> Value:
        """A small array's elements in variables (read more than once)."""
        if not value.shape or int(np.prod(value.shape)) > SMALL:
            return value
        names = {index: self.assign(value.at(index)) for index in value.indices()}
        return Value(value.shape, lambda index: names[tuple(index)])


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
