"""The supervisor engine: the three levels over a batch of environments (docs/architecture.md).

`Supervisor.step` takes one sample per environment of the batch and returns one `Feedback`.
It checks and normalises the inputs, gathers the batch's rows of the state, lets the executor
run the tick (the numpy executor: `executor.py`) and writes the rows back. All per-environment
state lives in numpy columns with a leading environment dimension (`state.py`), laid out by the
plan the model compiles to (`plan.py`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..lang import Model, load_model
from .executor import NumpyExecutor
from .feedback import Feedback
from .kernels import EvaluationError
from .kernels import count_nonzero as _count
from .plan import build_plan
from .state import State

NAN = np.nan


class Supervisor:
    """Evaluates a model on a batch of environments, one sample per environment per call.

    >>> sup = Supervisor(load_model("hri_disassembly"), n_envs=64)
    >>> fb = sup.step(fields, step=steps, episode=episodes)   # doctest: +SKIP
    >>> fb.reward, fb.hint, fb.fired(0), fb.events()          # doctest: +SKIP
    """

    def __init__(self, model: Model | str, n_envs: int = 1):
        if not isinstance(model, Model):
            model = load_model(model)
        self.model = model
        self.n_actions = len(model.action_names)
        self.action_low = np.asarray(model.action_low)
        self.action_high = np.asarray(model.action_high)
        self._shapes: dict[str, tuple] = dict(model.fields or {})
        self.plan = build_plan(model)
        self.executor = NumpyExecutor(self.plan)
        self._state = State(self.plan.layout, max(1, int(n_envs)))
        self._full_rows = np.arange(self._state.capacity)

    @property
    def n_envs(self) -> int:
        return self._state.capacity

    # ------------------------------------------------------------------------------- inputs
    def _fields(self, fields: Mapping, n: int) -> tuple[dict[str, np.ndarray], dict]:
        """The fields as float64 batch arrays, checked against the field shapes; and the shapes
        of fields seen for the first time (fixed once the tick succeeds)."""
        out, new = {}, {}
        shapes = self._shapes
        for name, value in fields.items():
            arr = (
                value
                if type(value) is np.ndarray and value.dtype == np.float64
                else np.asarray(value, dtype=np.float64)
            )
            shape = shapes.get(name)
            if shape is not None and arr.shape[1:] == shape and arr.shape[0] == n:
                out[name] = arr  # the common case, checked in one comparison
                continue
            if arr.ndim == 0 or arr.shape[0] != n:
                raise EvaluationError(
                    f"field {name!r}: expected a leading batch dimension of "
                    f"{n}, got shape {arr.shape}"
                )
            if shape is None:
                if arr.ndim > 1 or not np.isnan(arr).all():  # nil alone fits any shape
                    new[name] = arr.shape[1:]
            elif arr.ndim == 1 and shape and np.isnan(arr).all():
                arr = np.full((n, *shape), NAN)  # nil in every sample: missing, any shape
            elif arr.shape[1:] != shape:
                raise EvaluationError(
                    f"field {name!r}: expected shape {shape} per sample, got {arr.shape[1:]}"
                )
            out[name] = arr
        return out, new

    def check_fields(self, fields: Mapping) -> None:
        """Raise EvaluationError if one sample's fields do not fit the field shapes (declared by
        the model, or fixed by the first tick that evaluated the field)."""
        for name, value in fields.items():
            shape = self._shapes.get(name)
            got = value.shape if type(value) is np.ndarray else np.shape(value)
            if got == shape or value is None or (got == () and np.isnan(value)):
                continue  # it fits; missing data fits any shape
            if shape is not None:
                raise EvaluationError(
                    f"field {name!r}: expected shape {list(shape)}, got {list(got)}"
                )

    def field_shape(self, name: str) -> tuple | None:
        return self._shapes.get(name)

    def reset(self, env=None) -> None:
        """Forget the given environments (all by default): their next sample starts afresh."""
        seen = self._state.arrays[self.plan.env.seen]
        if env is None:
            seen[:] = False
        else:
            seen[np.asarray(env)] = False

    # ------------------------------------------------------------------------------- the tick
    def step(self, fields: Mapping, step, episode=None, t=None, reset=None, env=None) -> Feedback:
        """Evaluate one sample for each environment of the batch.

        fields: name -> array with a leading batch dimension N (NaN = missing data).
        step, episode, t, reset: arrays of length N (t defaults to step * dt; episode to 0).
        env: the environment index of each row (default 0..N-1); indices must be distinct.
        """
        step = np.asarray(step, dtype=np.float64).reshape(-1)
        n = len(step)
        st = self._state
        # the batch's state rows: None (all of them, in order: no gather and scatter), a
        # slice (an ascending run: contiguous copies), or the indices themselves
        if env is None:
            if n > st.capacity:
                self._grow(n)
            env = self._full_rows[:n]
            rows = None if n == st.capacity else slice(0, n)
        else:
            env = np.asarray(env, dtype=np.int64).reshape(-1)
            if len(env) != n:
                raise ValueError(f"env has {len(env)} entries for a batch of {n}")
            if n and (env.min() < 0):
                raise ValueError("environment indices must be >= 0")
            if n and env.max() >= st.capacity:
                self._grow(int(env.max()) + 1)
            first = int(env[0]) if n else 0
            if n and env[-1] - first == n - 1 and (n == 1 or not _count(np.diff(env) != 1)):
                rows = None if n == st.capacity else slice(first, first + n)
            elif len(np.unique(env)) != n:
                raise ValueError(
                    "an environment appears twice in one batch; send its samples in separate calls"
                )
            else:
                rows = env
        episode = (
            np.zeros(n, dtype=np.int64)
            if episode is None
            else np.asarray(episode, dtype=np.int64).reshape(-1)
        )
        dt = self.model.dt
        if t is None:
            t = step * dt
        else:
            t = np.asarray(t, dtype=np.float64).reshape(-1)
            missing = np.isnan(t)
            if missing.any():
                t = np.where(missing, step * dt, t)
        if reset is not None:
            reset = np.asarray(reset, dtype=bool).reshape(-1)
        if not (len(episode) == len(t) == n and (reset is None or len(reset) == n)):
            raise ValueError("step, episode, t and reset must have the same length")

        field_arrays, new_shapes = self._fields(fields, n)
        L = st.gather(rows)
        e = self.plan.env
        fresh = (episode != L[e.episode]) | ~L[e.seen]  # a new episode: close the old one
        if reset is not None:
            fresh |= reset
        ctx = self.executor.context(
            n=n, rows=rows, state=st, local=L, fields=field_arrays, shapes=self._shapes,
            step=step, t=t,
        )  # fmt: skip
        fb = self.executor.tick(ctx, env, episode, fresh)
        if new_shapes:
            self._shapes.update(new_shapes)
        st.scatter(rows, L)
        return fb

    def _grow(self, capacity: int) -> None:
        capacity = max(capacity, 2 * self._state.capacity)
        self._state.grow(capacity)
        self._full_rows = np.arange(capacity)
