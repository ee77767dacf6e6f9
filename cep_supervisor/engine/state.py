"""The engine's per-environment state: one column (a numpy array with a leading environment
dimension) per slot, addressed by integer slots that the plan hands out for typed keys.

A tick works on its batch's rows of every column (`gather`), and writes them back at its end
(`scatter`): a tick that fails changes nothing. Slots are allocated once, when a model is
planned; a history whose shape is known only from the data (`lag` of an undeclared field) gets
its column on first use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


class StateKey(NamedTuple):
    """What a column holds: `owner` (env, observation, step, situation, history, path,
    solution), the name of the thing it belongs to, and which of its values."""

    owner: str
    name: str
    attr: str


@dataclass(frozen=True)
class SlotSpec:
    key: StateKey
    fill: object  # the value of a fresh environment (and after an episode boundary)
    dtype: type
    shape: tuple | None  # per environment; None: known on first use
    owned: bool  # never handed out (to a Feedback, the caller): reset in place


class StateLayout:
    """The slots of one model's state, in allocation order."""

    def __init__(self) -> None:
        self.specs: list[SlotSpec] = []
        self.index: dict[StateKey, int] = {}

    def add(self, key: StateKey, fill, dtype, shape: tuple | None = (), owned=False) -> int:
        if key in self.index:
            raise ValueError(f"state slot {key} allocated twice")
        self.index[key] = len(self.specs)
        self.specs.append(SlotSpec(key, fill, dtype, shape, owned))
        return self.index[key]

    def __len__(self) -> int:
        return len(self.specs)


class State:
    """The columns of a layout for `capacity` environments, grown on demand."""

    def __init__(self, layout: StateLayout, capacity: int):
        self.layout = layout
        self.capacity = capacity
        self.arrays: list[np.ndarray | None] = [
            None if s.shape is None else np.full((capacity, *s.shape), s.fill, dtype=s.dtype)
            for s in layout.specs
        ]

    def allocate(self, slot: int, shape: tuple) -> np.ndarray:
        """The column of a slot whose shape is known from the data, (re)made for `shape`."""
        spec = self.layout.specs[slot]
        arr = self.arrays[slot] = np.full((self.capacity, *shape), spec.fill, dtype=spec.dtype)
        return arr

    def grow(self, capacity: int) -> None:
        if capacity <= self.capacity:
            return
        for i, arr in enumerate(self.arrays):
            if arr is None:
                continue
            spec = self.layout.specs[i]
            bigger = np.full((capacity, *arr.shape[1:]), spec.fill, dtype=arr.dtype)
            bigger[: self.capacity] = arr
            self.arrays[i] = bigger
        self.capacity = capacity

    def drop_columns(self) -> None:
        """Free the columns while another form of the state (the compiled executor's packed
        one) is the live one; `PackedState.to_columns` makes them again."""
        self.arrays = [None] * len(self.arrays)

    def compact(self, keep: np.ndarray, capacity: int) -> None:
        """Keep only the rows `keep` (row i becomes old row keep[i]) in columns of `capacity`
        rows: new arrays, so that the old ones' memory goes back."""
        for i, arr in enumerate(self.arrays):
            if arr is None:
                continue
            spec = self.layout.specs[i]
            smaller = np.full((capacity, *arr.shape[1:]), spec.fill, dtype=arr.dtype)
            smaller[: len(keep)] = arr[keep]
            self.arrays[i] = smaller
        self.capacity = capacity

    def rows(self, rows: np.ndarray) -> list[np.ndarray | None]:
        """Copies of the rows' columns, row i being rows[i] (None: a column not made yet):
        what a snapshot holds (`restored` makes the state of them again)."""
        return [None if a is None else a[rows] for a in self.arrays]

    @classmethod
    def restored(cls, layout: StateLayout, columns: list, capacity: int) -> State:
        """The state whose first rows are `columns` (as `rows` gave them), the rest fresh, in
        `capacity` rows. ValueError, naming the slot, where a column does not fit the layout:
        another count, dtype, number of rows, or shape."""
        if len(columns) != len(layout.specs):
            raise ValueError(f"{len(columns)} state columns, the model's layout has "
                             f"{len(layout.specs)}")  # fmt: skip
        given = [c for c in columns if c is not None]
        n = len(given[0]) if given else 0
        if capacity < n:
            raise ValueError(f"{n} rows do not fit a state of {capacity}")
        state = cls(layout, capacity)
        for slot, (spec, column) in enumerate(zip(layout.specs, columns, strict=True)):
            if column is None:
                if spec.shape is not None:
                    raise ValueError(f"state slot {'/'.join(spec.key)} is missing")
                continue
            problem = None
            if column.dtype != np.dtype(spec.dtype):
                problem = f"dtype {column.dtype}, not {np.dtype(spec.dtype)}"
            elif column.ndim < 1 or len(column) != n:
                problem = f"shape {list(column.shape)}: not {n} rows"
            elif spec.shape is not None and column.shape[1:] != tuple(spec.shape):
                problem = f"shape {list(column.shape[1:])} per row, not {list(spec.shape)}"
            if problem:
                raise ValueError(f"state slot {'/'.join(spec.key)} has {problem}")
            arr = state.arrays[slot] if spec.shape is not None else state.allocate(
                slot, column.shape[1:])  # fmt: skip
            arr[:n] = column
        return state

    def gather(self, rows) -> list:
        """The rows' columns: the state's own for all rows (None), else copies."""
        if rows is None:
            return list(self.arrays)
        return [None if a is None else take(a, rows) for a in self.arrays]

    def scatter(self, rows, local: list) -> None:
        if rows is None:
            self.arrays[:] = local
            return
        arrays = self.arrays
        for i, value in enumerate(local):
            if value is not None:
                arrays[i][rows] = value

    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays if a is not None)


def take(arr: np.ndarray, rows) -> np.ndarray:
    """A copy of the rows (a slice or indices) of a state column."""
    return arr[rows].copy() if type(rows) is slice else arr[rows]
