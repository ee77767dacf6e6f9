"""The supervisor engine: the three levels over a batch of environments (docs/architecture.md).

`Supervisor.step` takes one sample per environment of the batch and returns one `Feedback`.
It checks and normalises the inputs once and lets its executor run the tick (the contract:
`executor.py`): the numpy executor (the levels as numpy operations over the batch) or the
compiled one (`compiled/`: the plan as one native loop, in place on the packed state). Each
executor owns its state, the per-environment columns laid out by the plan the model
compiles to (`plan.py`, `state.py`); the state goes with a change of executor.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from importlib.util import find_spec

import numpy as np

from ..lang import Model, load_model
from .executor import NumpyExecutor, Unsupported
from .feedback import Feedback
from .kernels import EvaluationError
from .plan import build_plan

NAN = np.nan
BACKENDS = ("auto", "numpy", "compiled")
_F8, _I8, _B1 = np.dtype(np.float64), np.dtype(np.int64), np.dtype(bool)
_count = np.count_nonzero


def _vector(x, dtype) -> np.ndarray:
    """x as a flat array of dtype: itself where it is one already (the common case, cheap)."""
    if type(x) is np.ndarray and x.dtype is dtype and x.ndim == 1:
        return x
    return np.asarray(x, dtype=dtype).reshape(-1)


log = logging.getLogger("cep_supervisor.engine")


class Supervisor:
    """Evaluates a model on a batch of environments, one sample per environment per call.

    >>> sup = Supervisor(load_model("hri_disassembly"), n_envs=64)
    >>> fb = sup.step(fields, step=steps, episode=episodes)   # doctest: +SKIP
    >>> fb.reward, fb.hint, fb.fired(0), fb.events()          # doctest: +SKIP
    """

    def __init__(
        self, model: Model | str, n_envs: int = 1, backend: str | None = None, progress=None
    ):
        """backend: "numpy", "compiled" (numba; a model it cannot take is a ValueError that
        says why), or "auto" (compiled where numba is installed and the model compiles, else
        numpy, with the reason in `backend_reason`); None: $CEP_SUPERVISOR_BACKEND, else
        "auto". progress: called with a message before a compilation that is not cached yet
        (it takes seconds)."""
        if not isinstance(model, Model):
            model = load_model(model)
        backend = backend or os.environ.get("CEP_SUPERVISOR_BACKEND") or "auto"
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        self.model = model
        self.n_actions = len(model.action_names)
        self.action_low = np.asarray(model.action_low)
        self.action_high = np.asarray(model.action_high)
        self._shapes: dict[str, tuple] = dict(model.fields or {})
        self.plan = build_plan(model)
        # the fields the model reads (declared or named in its expressions): the only ones a
        # tick takes, and the only shapes remembered, so that the engine's memory of names is
        # the model's, whatever names the samples bring. A Python observer reads any field:
        # a model with one takes them all, their shapes not remembered.
        self.fields_read = frozenset(self.plan.fields_read) | frozenset(self._shapes)
        self.takes_all_fields = bool(self.plan.observers)
        # False: the shapes of fields the model reads but does not declare are each tick's
        # own (its caller, a Session, holds them per environment: docs/architecture.md)
        self.fixes_shapes = True
        self.executor = NumpyExecutor(self.plan, max(1, int(n_envs)))
        self._all_rows = np.arange(self.executor.capacity)
        self._progress = progress
        self.backend_asked = backend
        self.backend, self._reason = "numpy", "asked for"
        if backend != "numpy":
            self._use_compiled()

    # ------------------------------------------------------------------------------- backend
    def _use_compiled(self) -> bool:
        """Hand the state to the compiled executor; False (and the reason in
        `backend_reason`) where it cannot take the model."""
        if find_spec("numba") is None:
            return self._cannot_compile("numba is not installed (pip install numba)")
        from .compiled.executor import CompiledExecutor

        try:
            executor = CompiledExecutor(
                self.plan, self._shapes, state=self.executor.columns(), progress=self._progress
            )
        except Unsupported as exc:
            return self._cannot_compile(str(exc))
        self.executor = executor
        self.backend = "compiled"
        return True

    @property
    def backend_reason(self) -> str:
        """Why this executor runs the model (cached or compiled, or why not the compiled)."""
        return self.executor.reason if self.backend == "compiled" else self._reason

    def _cannot_compile(self, reason: str) -> bool:
        if self.backend_asked == "compiled":
            raise ValueError(
                f"the compiled executor cannot take model {self.model.name!r}: {reason}"
            )
        if self.backend != "numpy" or self.backend_reason != reason:
            log.warning("model %r runs on the numpy executor: %s", self.model.name, reason)
        self._use_numpy(reason)
        return False

    def _use_numpy(self, reason: str) -> None:
        if self.executor.name != "numpy":
            self.executor = NumpyExecutor(self.plan, state=self.executor.columns())
        self.backend, self._reason = "numpy", reason

    def use(self, backend: str) -> None:
        """Run the next ticks on another executor ("numpy" or "compiled"); the state goes
        with them."""
        if backend == "numpy":
            self._use_numpy("asked for")
        elif backend == "compiled":
            self.backend_asked = "compiled"
            if self.executor.name != "compiled":
                self._use_compiled()
        else:
            raise ValueError(f"backend must be numpy or compiled, got {backend!r}")

    def state_bytes(self) -> int:
        """The memory the per-environment state takes now (both forms, where both are held)."""
        return self.executor.state_bytes()

    @property
    def n_envs(self) -> int:
        return self.executor.capacity

    # ------------------------------------------------------------------------------- inputs
    def _fields(self, fields: Mapping, n: int) -> tuple[dict[str, np.ndarray], dict]:
        """The fields the model reads as float64 batch arrays, checked against the field
        shapes; and the shapes of those seen for the first time (fixed once the tick succeeds,
        where the engine fixes shapes). A field the model does not read is left out."""
        shapes, read, every = self._shapes, self.fields_read, self.takes_all_fields
        for name, value in fields.items():  # the common case: every field as it should be
            shape = shapes.get(name)
            if (
                type(value) is not np.ndarray
                or value.dtype is not _F8
                or shape is None
                or value.shape[1:] != shape
                or len(value) != n
            ):
                break
        else:
            return fields, {}
        out, new = {}, {}
        for name, value in fields.items():
            if name not in read:
                if every:  # (an observer's: passed on, its shape not remembered)
                    out[name] = value if type(value) is np.ndarray else np.asarray(value, _F8)
                continue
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

    def field_shape(self, name: str) -> tuple | None:
        """The shape a field must have: declared, or fixed by the first tick that showed it
        (where the engine fixes shapes); None: any."""
        return self._shapes.get(name)

    def reset(self, env=None) -> None:
        """Forget the given environments (all by default): their next sample starts afresh."""
        self.executor.reset(slice(None) if env is None else np.asarray(env))

    def compact(self, keep, capacity: int | None = None) -> None:
        """Keep the state of the environments `keep` only (distinct indices), renumbered: row
        i is then what row keep[i] was, and every other environment is forgotten. The state
        shrinks to `capacity` rows (default: as many as are kept) and the memory of the rest
        goes back: what a service does when many environments it served went away."""
        keep = np.asarray(keep, dtype=np.int64).reshape(-1)
        if len(np.unique(keep)) != len(keep):
            raise ValueError("compact: an environment is kept twice")
        if len(keep) and (keep.min() < 0 or keep.max() >= self.n_envs):
            raise ValueError(f"compact: environments are 0..{self.n_envs - 1}")
        capacity = max(1, len(keep) if capacity is None else int(capacity))
        if capacity < len(keep):
            raise ValueError(f"compact: {len(keep)} environments do not fit {capacity} rows")
        self.executor.compact(keep, capacity)
        self._all_rows = np.arange(capacity)

    def state_keys(self) -> list[str]:
        """The slots of the state's layout, each as `owner/name/attr`: what a snapshot of
        the state fits (the model's plan)."""
        return ["/".join(spec.key) for spec in self.plan.layout.specs]

    def snapshot(self, env) -> list:
        """Copies of the environments' state (distinct indices), row i being env[i]'s: one
        array (or None) per slot of `state_keys`, whatever the executor. Changes nothing."""
        env = np.asarray(env, dtype=np.int64).reshape(-1)
        if len(env) and env.max() >= self.n_envs:  # (rows not ticked yet: fresh ones)
            self._grow(int(env.max()) + 1)
        return self.executor.snapshot(env)

    def restore(self, columns: list, capacity: int | None = None) -> None:
        """The state made anew of a `snapshot`'s columns: environment i is row i of them,
        every other is fresh (in `capacity` rows, default as many). ValueError, changing
        nothing, where they do not fit this model's layout."""
        given = [c for c in columns if c is not None]
        capacity = max(1, len(given[0]) if given else 0, capacity or 0)
        self.executor.restore(columns, capacity)
        self._all_rows = np.arange(capacity)

    # ------------------------------------------------------------------------------- the tick
    def step(self, fields: Mapping, step, episode=None, t=None, reset=None, env=None) -> Feedback:
        """Evaluate one sample for each environment of the batch.

        fields: name -> array with a leading batch dimension N (NaN = missing data).
        step, episode, t, reset: arrays of length N (t defaults to step * dt; episode to 0).
        env: the environment index of each row (default 0..N-1); indices must be distinct.
        """
        step = _vector(step, _F8)
        n = len(step)
        rows = self._rows(env, n)
        episode = np.zeros(n, dtype=np.int64) if episode is None else _vector(episode, _I8)
        t = None if t is None else _vector(t, _F8)
        reset = None if reset is None else _vector(reset, _B1)
        if not (len(episode) == n and (t is None or len(t) == n)
                and (reset is None or len(reset) == n)):  # fmt: skip
            raise ValueError("step, episode, t and reset must have the same length")
        fields, new = self._fields(fields, n)
        shapes = {**self._shapes, **new} if new else self._shapes
        try:
            fb = self.executor.tick(rows, fields, shapes, step, t, episode, reset)
        except Unsupported as exc:  # shapes the compiled one cannot take: numpy from now on
            self._cannot_compile(str(exc))
            fb = self.executor.tick(rows, fields, shapes, step, t, episode, reset)
        if new and self.fixes_shapes:
            self._shapes.update(new)
        return fb

    def _rows(self, env, n: int) -> np.ndarray:
        """The batch's engine rows, checked (distinct, >= 0), the state grown to hold them."""
        if env is None:
            if n > self.n_envs:
                self._grow(n)
            return self._all_rows[:n]
        env = _vector(env, _I8)
        if len(env) != n:
            raise ValueError(f"env has {len(env)} entries for a batch of {n}")
        if n > 1 or (n and env[0] < 0):
            if env.min() < 0:
                raise ValueError("environment indices must be >= 0")
            ascending = env[-1] - env[0] == n - 1 and not _count(np.diff(env) != 1)
            if not ascending and len(np.unique(env)) != n:
                raise ValueError(
                    "an environment appears twice in one batch; send its samples in separate calls"
                )
        if n and env.max() >= self.n_envs:
            self._grow(int(env.max()) + 1)
        return env

    def _grow(self, capacity: int) -> None:
        capacity = max(capacity, 2 * self.n_envs)
        self.executor.grow(capacity)
        self._all_rows = np.arange(capacity)
