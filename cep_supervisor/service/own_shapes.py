"""The shapes of the fields a model reads but does not declare: each environment's own, fixed
by its first sample that sends one, so that no environment's shapes bind another's
(docs/architecture.md). The session asks here which rows misfit their environment's shapes,
which rows of a burst share shapes (one engine tick each), and fixes the new ones."""

from __future__ import annotations

import numpy as np

from .intake import Columns


class OwnShapes:
    """`names`: the fields the model reads undeclared; `fixed`: engine row -> name -> the
    shape that row's environment fixed."""

    def __init__(self, names: tuple[str, ...]):
        self.names = names
        self.fixed: dict[int, dict[str, tuple]] = {}

    @staticmethod
    def sent(columns: Columns, name: str, rows: np.ndarray) -> list:
        """The shape of field `name` in each of the rows (None: not sent, or nil)."""
        values = columns.fields[name]
        if isinstance(values, np.ndarray):
            given = columns.given.get(name)
            sent = np.ones(len(rows), dtype=bool) if given is None else given[rows]
            if values.ndim == 1:
                sent &= ~np.isnan(values[rows])
            got = values.shape[1:]
            return [got if s else None for s in sent.tolist()]
        picked = (values[i] for i in rows.tolist())
        return [None if v is None or (v.shape == () and v != v) else v.shape for v in picked]

    def of_rows(self, columns: Columns, rows: np.ndarray, slots: np.ndarray) -> dict:
        """Per field of `names` that the rows send: each row's shape of it, what it sends or
        else what its environment fixed (None: either)."""
        fixed = self.fixed
        out = {}
        for name in self.names:
            if name in columns.fields:
                sent = self.sent(columns, name, rows)
                out[name] = [got if got is not None else fixed.get(slot, {}).get(name)
                             for got, slot in zip(sent, slots.tolist(), strict=True)]  # fmt: skip
        return out

    def groups(self, columns: Columns, rows: np.ndarray, slots: np.ndarray) -> list[np.ndarray]:
        """The positions of the rows whose fields of `names` have the same shapes: one tick
        each."""
        shapes = self.of_rows(columns, rows, slots)
        groups: dict[tuple, list] = {}
        for j, key in enumerate(zip(*shapes.values(), strict=True)) if shapes else ():
            groups.setdefault(key, []).append(j)
        return [np.asarray(g, dtype=np.intp) for g in groups.values()] or [np.arange(len(rows))]

    def fix(self, columns: Columns, rows: np.ndarray, slots: np.ndarray) -> None:
        """The shapes the evaluated rows sent, fixed for their environments where new."""
        fixed = self.fixed
        for name in self.names:
            if name in columns.fields:
                sent = self.sent(columns, name, rows)
                for got, slot in zip(sent, slots.tolist(), strict=True):
                    if got is not None:
                        fixed.setdefault(slot, {}).setdefault(name, got)

    def problems(self, columns: Columns, name: str, rows, slots, reasons: dict) -> None:
        """Why rows (positions in `rows`) that send field `name` in another shape than their
        environment fixed are bad_shape, into `reasons` (a row's first reason stays)."""
        fixed = self.fixed
        sent = self.sent(columns, name, rows)
        for j, (got, slot) in enumerate(zip(sent, slots.tolist(), strict=True)):
            own = fixed.get(slot, {}).get(name)
            if got is not None and own is not None and got != own:
                reasons.setdefault(j, f"field {name!r}: expected shape {list(own)}, got "
                                      f"{list(got)}")  # fmt: skip

    def renumbered(self, keep: list[int]) -> None:
        """Row keep[k] is row k from now on (the session compacted its rows)."""
        fixed = self.fixed
        self.fixed = {new: fixed[old] for new, old in enumerate(keep) if old in fixed}

    def snapshot(self, rows: list[int]) -> dict[int, dict[str, tuple]]:
        """What rows[k] fixed, as row k's (a snapshot's)."""
        fixed = self.fixed
        return {k: dict(fixed[row]) for k, row in enumerate(rows) if row in fixed}
