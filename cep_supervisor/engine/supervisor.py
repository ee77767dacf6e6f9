"""The supervisor engine: the three levels over a batch of environments (docs/architecture.md).

`Supervisor.step` takes one sample per environment of the batch and returns one `Feedback`.
It checks and normalises the inputs and lets an executor run the tick: the numpy executor
(`executor.py`: the batch's rows of the state gathered, the levels as numpy operations, the
rows written back) or the compiled one (`compiled/`: the plan as one native loop, in place on
the packed state). All per-environment state lives in columns with a leading environment
dimension (`state.py`), laid out by the plan the model compiles to (`plan.py`); either
executor can run any tick, the state going from one form to the other when they take turns.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from importlib.util import find_spec

import numpy as np

from ..lang import Model, load_model
from .executor import NumpyExecutor
from .feedback import Feedback
from .kernels import EvaluationError
from .kernels import count_nonzero as _count
from .plan import build_plan
from .state import State

NAN = np.nan
BACKENDS = ("auto", "numpy", "compiled")
_F8, _I8, _B1 = np.dtype(np.float64), np.dtype(np.int64), np.dtype(bool)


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
        self.executor = NumpyExecutor(self.plan)
        self._state = State(self.plan.layout, max(1, int(n_envs)))
        self._full_rows = np.arange(self._state.capacity)
        self._no_reset: np.ndarray | None = None
        self._cached_inputs: dict[int, tuple] = {}  # n -> defaults of episode, reset, t, env
        self._batch_layouts: dict[int, tuple] = {}  # n -> the fields' shapes, for a kernel
        self._compiled = None  # the compiled executor of the current field shapes
        self._packed = None  # the state packed for it, when it ran last
        self._progress = progress
        self.backend_asked = backend
        self.backend, self.backend_reason = "numpy", "asked for"
        if backend != "numpy":
            self._choose_compiled(self._shapes, wait=True)

    # ------------------------------------------------------------------------------- backend
    def _choose_compiled(self, shapes: dict, wait: bool = False) -> bool:
        """Make (or load) the compiled executor for these field shapes; False (and the reason
        in `backend_reason`) where it cannot be had. With `wait`, fields whose shape is not
        known yet wait for the first tick (the kernel is specialised to the shapes)."""
        if find_spec("numba") is None:
            return self._cannot_compile("numba is not installed (pip install numba)")
        wanted = {name: shapes.get(name) for name in self.plan.fields_read}
        known = {k: tuple(v) for k, v in wanted.items() if v is not None}
        if self._compiled is not None and self._compiled.field_shapes == known:
            return True
        if wait and len(known) < len(wanted):
            self.backend, self.backend_reason = "compiled", "waits for the fields' shapes"
            return True
        from .compiled.executor import CompiledExecutor, Unsupported

        try:
            compiled = CompiledExecutor(self.plan, wanted, progress=self._progress)
        except Unsupported as exc:
            return self._cannot_compile(str(exc))
        if self._packed is not None and self._compiled is not None:  # another layout: unpack
            self._packed.to_columns(self._state)
            self._packed = None
        self._compiled = compiled
        self.backend, self.backend_reason = "compiled", (
            "loaded from the cache" if compiled.cached else
            f"compiled in {compiled.compile_seconds:.1f} s"
        )  # fmt: skip
        return True

    def _cannot_compile(self, reason: str) -> bool:
        if self.backend_asked == "compiled":
            raise ValueError(
                f"the compiled executor cannot take model {self.model.name!r}: {reason}"
            )
        if self.backend != "numpy" or self.backend_reason != reason:
            log.warning("model %r runs on the numpy executor: %s", self.model.name, reason)
        self.backend, self.backend_reason = "numpy", reason
        return False

    def use(self, backend: str) -> None:
        """Run the next ticks on another executor ("numpy" or "compiled"); the state goes
        with them."""
        if backend == "numpy":
            self.backend, self.backend_reason = "numpy", "asked for"
        elif backend == "compiled":
            self.backend_asked = "compiled"
            self._choose_compiled(self._shapes)
        else:
            raise ValueError(f"backend must be numpy or compiled, got {backend!r}")

    def _columns(self) -> State:
        """The state as the numpy executor's columns (unpacked if the compiled one ran last)."""
        if self._packed is not None:
            self._packed.to_columns(self._state)
            self._packed = None
        return self._state

    def state_bytes(self) -> int:
        """The memory the per-environment state takes now (both forms, where both are held)."""
        packed = self._packed.nbytes() if self._packed is not None else 0
        return packed + self._state.nbytes()

    @property
    def n_envs(self) -> int:
        return self._state.capacity if self._packed is None else self._packed.capacity

    # ------------------------------------------------------------------------------- inputs
    def _fields(self, fields: Mapping, n: int) -> tuple[dict[str, np.ndarray], dict]:
        """The fields as float64 batch arrays, checked against the field shapes; and the shapes
        of fields seen for the first time (fixed once the tick succeeds)."""
        shapes = self._shapes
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

    def _kernel_arguments(self, fields: Mapping, n: int) -> list | None:
        """The compiled kernel's field arguments where every field of the batch is as it
        should be (a C-contiguous float64 array of its known shape, the kernel's fields all
        there), checked in one pass; else None, and `_fields` takes them the general way."""
        compiled = self._compiled
        known = self._batch_layouts.get(n)
        if known is None or known[0] is not compiled:
            position = {name: k for k, name in enumerate(compiled.fields)}
            layout = {
                name: ((n, *shape), position.get(name, -1)) for name, shape in self._shapes.items()
            }
            known = self._batch_layouts[n] = (compiled, layout, len(position))
        _, layout, count = known
        args, filled = [None] * count, 0
        for name, value in fields.items():
            entry = layout.get(name)
            if (
                entry is None
                or type(value) is not np.ndarray
                or value.dtype is not _F8
                or value.shape != entry[0]
            ):
                return None
            if entry[1] >= 0:
                if not value.flags.c_contiguous:
                    return None
                args[entry[1]] = value
                filled += 1
        return args if filled == count else None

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
        rows = slice(None) if env is None else np.asarray(env)
        if self._packed is not None:
            matrix, start, _ = self._compiled.layout.columns[self.plan.env.seen]
            self._packed.B[rows, start] = False
            return
        self._state.arrays[self.plan.env.seen][rows] = False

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
        if self._packed is not None:
            self._packed.compact(keep, capacity)
            self._state.capacity = capacity  # (its columns were dropped when it was packed)
        else:
            self._state.compact(keep, capacity)
        self._full_rows = np.arange(capacity)
        self._no_reset = None

    # ------------------------------------------------------------------------------- the tick
    def step(self, fields: Mapping, step, episode=None, t=None, reset=None, env=None) -> Feedback:
        """Evaluate one sample for each environment of the batch.

        fields: name -> array with a leading batch dimension N (NaN = missing data).
        step, episode, t, reset: arrays of length N (t defaults to step * dt; episode to 0).
        env: the environment index of each row (default 0..N-1); indices must be distinct.
        """
        step = _vector(step, _F8)
        n = len(step)
        if self.backend == "compiled" and self._compiled is not None:
            fb = self._step_fast(fields, step, n, episode, t, reset, env)
            if fb is not None:
                return fb
        st = self._state if self._packed is None else self._packed
        # the batch's state rows: None (all of them, in order: no gather and scatter), a
        # slice (an ascending run: contiguous copies), or the indices themselves
        if env is None:
            if n > st.capacity:
                self._grow(n)
            env = self._full_rows[:n]
            rows = None if n == st.capacity else slice(0, n)
        else:
            env = _vector(env, _I8)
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
        episode = np.zeros(n, dtype=np.int64) if episode is None else _vector(episode, _I8)
        dt = self.model.dt
        if t is None:
            t = step * dt
        else:
            t = _vector(t, _F8)
            missing = np.isnan(t)
            if missing.any():
                t = np.where(missing, step * dt, t)
        if reset is not None:
            reset = _vector(reset, _B1)
        if not (len(episode) == len(t) == n and (reset is None or len(reset) == n)):
            raise ValueError("step, episode, t and reset must have the same length")

        field_arrays, new_shapes = self._fields(fields, n)
        if self.backend == "compiled" and (
            (self._compiled is not None and not new_shapes)  # the common case, checked first
            or self._choose_compiled({**self._shapes, **new_shapes})
        ):
            fb = self._step_compiled(field_arrays, step, t, episode, reset, env)
            if new_shapes:
                self._shapes.update(new_shapes)
                self._batch_layouts.clear()
            return fb
        st = self._columns()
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
            self._batch_layouts.clear()
        st.scatter(rows, L)
        return fb

    def _step_fast(self, fields, step, n, episode, t, reset, env) -> Feedback | None:
        """The compiled executor's tick, with its inputs checked as `step` checks them (the
        kernel fills in a missing t); None where a field shows a shape for the first time
        (`step` takes it the general way)."""
        cached = self._cached_inputs.get(n)
        if cached is None:
            cached = self._cached_inputs[n] = (
                np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool), np.zeros(0), np.arange(n)
            )  # fmt: skip
        if env is None:
            if n > len(self._full_rows):
                self._grow(n)
            env = cached[3]
        else:
            env = _vector(env, _I8)
            if len(env) != n:
                raise ValueError(f"env has {len(env)} entries for a batch of {n}")
            if n > 1 or (n and env[0] < 0):
                if env.min() < 0:
                    raise ValueError("environment indices must be >= 0")
                if (
                    not (env[-1] - env[0] == n - 1 and not _count(np.diff(env) != 1))
                    and len(np.unique(env)) != n
                ):
                    raise ValueError(
                        "an environment appears twice in one batch; send its samples in "
                        "separate calls"
                    )
            if n and env.max() >= len(self._full_rows):
                self._grow(int(env.max()) + 1)
        episode = cached[0] if episode is None else _vector(episode, _I8)
        t = cached[2] if t is None else _vector(t, _F8)
        reset = cached[1] if reset is None else _vector(reset, _B1)
        if not (len(episode) == n and len(t) in (0, n) and len(reset) == n):
            raise ValueError("step, episode, t and reset must have the same length")
        compiled = self._compiled
        args = self._kernel_arguments(fields, n)  # the common case, checked in one pass
        if args is None:
            fields, new_shapes = self._fields(fields, n)
            if new_shapes:
                return None
            args = compiled.arguments_of(fields, n)
        if self._packed is None:
            self._pack()
        return compiled.run(self._packed, env, env, args, step, t, episode, reset)

    def _step_compiled(self, fields, step, t, episode, reset, env) -> Feedback:
        compiled = self._compiled
        if self._packed is None:  # the numpy executor ran last, or none did
            self._pack()
        n = len(step)
        if reset is None:
            if self._no_reset is None or len(self._no_reset) != n:
                self._no_reset = np.zeros(n, dtype=bool)
            reset = self._no_reset
        args = compiled.arguments_of(fields, n)
        return compiled.run(self._packed, env, env, args, step, t, episode, reset)

    def _pack(self) -> None:
        """Pack the state for the compiled executor: the packed form is the live one from now
        on, and the columns are dropped (no second copy; `_columns` makes them again)."""
        from .compiled.executor import PackedState

        self._packed = PackedState.of_columns(self.plan, self._compiled.layout, self._state)
        self._state.drop_columns()

    def _grow(self, capacity: int) -> None:
        capacity = max(capacity, 2 * self.n_envs)
        self._state.grow(capacity)
        if self._packed is not None:
            self._packed.grow(capacity)
        self._full_rows = np.arange(capacity)
