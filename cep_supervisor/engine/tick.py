"""What the numpy kernels see during one tick: the batch's fields, time, state rows, caches.

`TickContext` is the one contract between the numpy executor's levels and its kernels
(`kernels.py`): the kernels read fields, interval points, histories, observers and trajectory
features through its methods, never the engine's state directly.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from . import trajectory as T
from .kernels import EvaluationError
from .plan import IntervalSlots, PathPlan
from .state import State, take

NAN = np.nan


def as_batch(x, n: int) -> np.ndarray:
    """A value of every row: a scalar broadcast to n rows, an array as it is."""
    x = np.asarray(x, dtype=np.float64)
    return np.full(n, x) if x.ndim == 0 else x


class TickContext:
    """One tick of a batch of `n` samples. `local` holds the batch's rows of every state
    column (slot -> array), `previous` the interval columns as they were at the end of the
    previous tick (for level II), `cache` one entry per kernel cache slot."""

    __slots__ = (
        "n",
        "rows",
        "state",
        "fields",
        "shapes",
        "step",
        "t",
        "last_step",
        "last_t",
        "local",
        "previous",
        "cache",
        "unknown",
        "first_tick",
        "any_first_tick",
        "observers",
        "paths",
        "_clean",
        "_observed",
        "_trajectories",
    )

    def __init__(self, *, n, rows, state: State, local: list, fields, shapes, step, t, observers,
                 paths, n_cache: int):  # fmt: skip
        self.n = n
        self.rows = rows  # None (all rows), a slice, or row indices
        self.state = state
        self.local = local
        self.fields = fields  # name -> (n, ...) float64
        self.shapes = shapes  # name -> the per-sample shape fixed so far
        self.step = step
        self.t = t
        self.last_step = None  # the previous sample's step and timestamp, per row (set by
        self.last_t = None  # the executor once the episode boundaries are applied)
        self.previous: list | None = None
        self.cache = [None] * n_cache
        self.unknown: dict[str, np.ndarray] = {}  # observation -> 0 where present, NaN where not
        self.first_tick = None  # rows at their episode's first tick (likewise)
        self.any_first_tick = False
        self.observers = observers
        self.paths: dict[tuple[str, str], PathPlan] = paths
        self._clean: dict[str, np.ndarray] = {}
        self._observed: dict[str, Mapping] = {}
        self._trajectories: dict = {}

    # ----------------------------------------------------------------------------- values
    def field(self, name: str) -> np.ndarray:
        """A field of every sample, infinities as missing (NaN); a field the samples lack is
        missing data (a scalar if its shape is not known)."""
        value = self._clean.get(name)
        if value is not None:
            return value
        value = self.fields.get(name)
        if value is None:
            shape = self.shapes.get(name)
            value = np.full((self.n,) + (shape or ()), NAN)
        else:
            inf = np.isinf(value)
            if inf.any():
                value = np.where(inf, NAN, value)
        self._clean[name] = value
        return value

    def point(self, slots: IntervalSlots, which: str, seconds: bool, previous: bool):
        """An interval's Start or End. An interval still going on is judged as of now (End =
        this tick + 1, or this sample's timestamp), or, read as of the end of the previous
        tick, as of then (End = the previous tick + 1, or the previous sample's timestamp)."""
        src = self.previous if previous else self.local
        if which == "start":
            return src[slots.start_t if seconds else slots.start]
        active = src[slots.active]
        if seconds:
            return np.where(active, self.last_t if previous else self.t, src[slots.end_t])
        now = self.last_step if previous else self.step
        return np.where(active, now + 1.0, src[slots.end])

    def history(self, slot: int, shape: tuple) -> np.ndarray:
        """This batch's rows of a per-environment history (NaN until written, and again after
        an episode boundary), its column made on first use once its shape is known."""
        value = self.local[slot]
        if value is None or value.shape[1:] != shape:
            held = self.state.arrays[slot]
            if held is not None and not np.isnan(held).all():  # another environment's
                key = self.state.layout.specs[slot].key
                raise EvaluationError(
                    f"{key.owner} {key.name!r} holds values of shape {list(held.shape[1:])}, "
                    f"this sample's are {list(shape)} (declare the field's shape in [fields])"
                )
            arr = self.state.allocate(slot, shape)
            value = self.local[slot] = arr if self.rows is None else take(arr, self.rows)
        return value

    def lag(self, slot: int, k: int, x):
        """x as it was k ticks ago in this episode (NaN before): a shift register per row."""
        x = as_batch(x, self.n)
        hist = self.history(slot, (k,) + x.shape[1:])
        self.local[slot] = np.concatenate((hist[:, 1:], x[:, None]), axis=1)
        return hist[:, 0]

    def first(self, slot: int, x):
        """x at the episode's first tick."""
        x = as_batch(x, self.n)
        kept = self.history(slot, x.shape[1:])
        if self.any_first_tick:
            mask = self.first_tick.reshape((-1,) + (1,) * (x.ndim - 1))
            kept = self.local[slot] = np.where(mask, x, kept)
        return kept

    def observed(self, observation: str) -> Mapping[str, np.ndarray]:
        """What a Python observer computes from this tick's fields (once per tick)."""
        values = self._observed.get(observation)
        if values is None:
            values = self._observed[observation] = self.observers[observation](self.fields, self.n)
        return values

    def trajectory(self, node) -> tuple[np.ndarray, np.ndarray]:
        """Known-true and known-false masks of a trajectory constraint (computed once, and the
        fit of a path once for every constraint on it)."""
        found = self._trajectories.get(node)
        if found is None:
            key = (node.observation, node.step)
            path = self._trajectories.get(key)
            if path is None:
                plan = self.paths[key]
                stats = {stat: self.local[slot] for stat, slot in plan.stats}
                path = self._trajectories[key] = T.features(stats, plan.epsilon)
            found = self._trajectories[node] = T.evaluate(path, node.arc, node.fuzzy)
        return found
