"""The compiled executor: a model's tick generated from its plan (`codegen.py`), compiled by
numba, cached on disk, and run in place on the packed state (docs/architecture.md). It keeps
the executor contract (`engine/executor.py`).

The packed state holds the numpy executor's columns, one column range per slot in one float64,
one int64 and one bool matrix (`PackedState.of_columns`, `to_columns`): the state goes from
one executor to the other when they take turns. A kernel is specialised to the field shapes
(`Kernel`); a tick that shows a field's shape for the first time gets a kernel of its own.
A kernel's source is written to the cache (`~/.cache/cep-supervisor/kernels`, or
`$CEP_SUPERVISOR_CACHE`), named by the hash of itself and of the versions that compile it,
and numba caches its machine code beside it: a model compiles once per machine, and a later
start loads it.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import platform
import sys
import time
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path

import numpy as np

from ..diagnose import overflow
from ..feedback import Feedback, distinct_rows
from ..kernels import EvaluationError
from ..plan import Plan
from ..state import State
from .codegen import CODEGEN_VERSION, Generator, Unsupported

__all__ = ["CompiledExecutor", "Kernel", "PackedState", "Unsupported", "cache_dir"]


def cache_dir() -> Path:
    """Where compiled kernels are kept: $CEP_SUPERVISOR_CACHE, else the user's cache."""
    given = os.environ.get("CEP_SUPERVISOR_CACHE")
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "cep-supervisor"


def _package_version() -> str:
    """The installed distribution's version (read from its metadata: the engine wing does not
    import the top package)."""
    try:
        return metadata.version("cep-supervisor")
    except metadata.PackageNotFoundError:
        return "unknown"


@functools.cache
def _runtime_hash() -> str:
    """The hash of runtime.py's source: a kernel's machine code holds the helpers it calls,
    so a change to them must not load a kernel cached before it."""
    from . import runtime

    return hashlib.sha256(Path(runtime.__file__).read_bytes()).hexdigest()[:16]


def _versions() -> str:
    import llvmlite
    import numba

    return "|".join(
        [
            f"cep-supervisor {_package_version()}",
            f"codegen {CODEGEN_VERSION}",
            f"runtime {_runtime_hash()}",
            f"numba {numba.__version__}",
            f"llvmlite {llvmlite.__version__}",
            f"numpy {np.__version__}",
            f"python {sys.version.split()[0]}",
            platform.machine(),
        ]
    )


class PackedState:
    """The state's columns packed in three matrices (capacity rows each)."""

    def __init__(self, plan: Plan, layout, capacity: int):
        self.plan = plan
        self.layout = layout
        self.capacity = capacity
        self.F = np.empty((capacity, layout.widths["F"]))
        self.I = np.empty((capacity, layout.widths["I"]), dtype=np.int64)
        self.B = np.empty((capacity, layout.widths["B"]), dtype=bool)
        self._fill(slice(None))

    def _matrix(self, name: str) -> np.ndarray:
        return {"F": self.F, "I": self.I, "B": self.B}[name]

    def _fill(self, rows) -> None:
        for slot, spec in enumerate(self.plan.layout.specs):
            matrix, start, shape = self.layout.columns[slot]
            width = int(np.prod(shape, dtype=np.int64))
            self._matrix(matrix)[rows, start : start + width] = spec.fill

    def grow(self, capacity: int) -> None:
        if capacity <= self.capacity:
            return
        old = self.capacity, self.F, self.I, self.B
        self.capacity = capacity
        self.F = np.empty((capacity, old[1].shape[1]))
        self.I = np.empty((capacity, old[2].shape[1]), dtype=np.int64)
        self.B = np.empty((capacity, old[3].shape[1]), dtype=bool)
        self._fill(slice(old[0], None))
        self.F[: old[0]], self.I[: old[0]], self.B[: old[0]] = old[1], old[2], old[3]

    def compact(self, keep: np.ndarray, capacity: int) -> None:
        """Keep only the rows `keep` (row i becomes old row keep[i]) in matrices of `capacity`
        rows (new ones: the old ones' memory goes back)."""
        old, k = (self.F, self.I, self.B), len(keep)
        self.capacity = capacity
        self.F = np.empty((capacity, old[0].shape[1]))
        self.I = np.empty((capacity, old[1].shape[1]), dtype=np.int64)
        self.B = np.empty((capacity, old[2].shape[1]), dtype=bool)
        self._fill(slice(k, None))
        self.F[:k], self.I[:k], self.B[:k] = old[0][keep], old[1][keep], old[2][keep]

    @classmethod
    def of_columns(cls, plan: Plan, layout, state) -> PackedState:
        """The numpy executor's columns (`state.State`), packed."""
        packed = cls(plan, layout, state.capacity)
        for slot, arr in enumerate(state.arrays):
            if arr is None:  # a history not made yet: its fill
                continue
            matrix, start, shape = layout.columns[slot]
            width = int(np.prod(shape, dtype=np.int64))
            if arr.shape[1:] != tuple(shape):
                raise Unsupported(f"slot {plan.layout.specs[slot].key} has another shape")
            packed._matrix(matrix)[:, start : start + width] = arr.reshape(len(arr), width)
        return packed

    def to_columns(self, state) -> None:
        """Write the packed columns back into the numpy executor's (`state.State`)."""
        state.grow(self.capacity)
        for slot in range(len(self.plan.layout.specs)):
            matrix, start, shape = self.layout.columns[slot]
            width = int(np.prod(shape, dtype=np.int64))
            block = self._matrix(matrix)[:, start : start + width]
            state.arrays[slot] = np.ascontiguousarray(block).reshape(self.capacity, *shape)

    def rows(self, rows: np.ndarray) -> list[np.ndarray]:
        """Copies of the rows' columns (as `state.State.rows` gives them)."""
        out = []
        for slot, spec in enumerate(self.plan.layout.specs):
            matrix, start, shape = self.layout.columns[slot]
            width = int(np.prod(shape, dtype=np.int64))
            block = self._matrix(matrix)[rows, start : start + width]
            out.append(block.reshape(len(rows), *shape).astype(spec.dtype, copy=False))
        return out

    def nbytes(self) -> int:
        return self.F.nbytes + self.I.nbytes + self.B.nbytes


def kernel_status(plan: Plan, field_shapes: dict) -> tuple[bool, str]:
    """(whether the compiled executor can take the model, a line saying so: cached or not,
    or why not), without compiling anything."""
    from importlib.util import find_spec

    if find_spec("numba") is None:
        return False, "numba is not installed (pip install numba)"
    wanted = {name: field_shapes.get(name) for name in plan.fields_read}
    unknown = sorted(k for k, v in wanted.items() if v is None)
    if unknown:
        return True, (
            f"compiled at the first tick: the shapes of {', '.join(unknown)} are not declared "
            "in [fields]"
        )
    try:
        source = Generator(plan, wanted).generate()
    except Unsupported as exc:
        return False, str(exc)
    key = hashlib.sha256((source + _versions()).encode()).hexdigest()[:24]
    if any((cache_dir() / "kernels" / "__pycache__").glob(f"tick_{key}*.nbi")):
        return True, f"compiled and cached in {cache_dir()}"
    return True, "not compiled yet: the first start compiles it, or check --compile now"


class CompiledExecutor:
    """The compiled executor: a kernel for the field shapes seen so far, on the packed state
    (made of the columns it was given at its first tick). `Unsupported` (at construction, or
    from a tick that shows new field shapes, before it changes anything) says why it cannot
    take the model."""

    name = "compiled"

    def __init__(self, plan: Plan, shapes: dict, capacity: int = 1, state: State | None = None,
                 progress=None):  # fmt: skip
        self.plan, self._progress = plan, progress
        self._state = state if state is not None else State(plan.layout, capacity)
        self._packed: PackedState | None = None
        self.kernel: Kernel | None = None
        self._seen: tuple | None = None  # the field shapes the kernel was last found for
        self._kernels: dict[tuple, Kernel] = {}  # by field shapes (where they are each tick's)
        self._no_reset: dict[int, np.ndarray] = {}
        wanted = self._wanted(shapes)
        if any(v is None for v in wanted.values()):  # specialised to them: the first tick
            self.reason = "waits for the fields' shapes"
        else:
            self._kernel_for(shapes)

    def _wanted(self, shapes: dict) -> dict:
        return {name: shapes.get(name) for name in self.plan.fields_read}

    def _kernel_for(self, shapes: dict) -> Kernel:
        """The kernel for these field shapes (made, or loaded, when they are new). Shapes
        are only ever added to: the same dict of the same length holds the same shapes."""
        seen = self._seen
        if seen is not None and seen[0] is shapes and seen[1] == len(shapes):
            return self.kernel
        known = {k: tuple(v) for k, v in self._wanted(shapes).items() if v is not None}
        kernel = self.kernel
        if kernel is None or kernel.field_shapes != known:
            key = tuple(sorted(known.items()))
            kernel = self._kernels.get(key)
            if kernel is None:
                kernel = Kernel(self.plan, self._wanted(shapes), progress=self._progress)
                if len(self._kernels) >= _KERNELS_KEPT:  # (the oldest goes)
                    del self._kernels[next(iter(self._kernels))]
                self._kernels[key] = kernel
            packed = self._packed
            if packed is not None and packed.layout != kernel.layout:  # through the columns
                _check_reshaped(self.plan, packed, kernel.layout)
                packed.to_columns(self._state)
                self._packed = None
            elif packed is not None:
                packed.layout = kernel.layout
            self.kernel = kernel
            self.reason = (
                "loaded from the cache" if kernel.cached else
                f"compiled in {kernel.compile_seconds:.1f} s"
            )  # fmt: skip
        self._seen = (shapes, len(shapes))
        return kernel

    @property
    def capacity(self) -> int:
        return self._state.capacity if self._packed is None else self._packed.capacity

    def grow(self, capacity: int) -> None:
        self._state.grow(capacity)
        if self._packed is not None:
            self._packed.grow(capacity)

    def compact(self, keep: np.ndarray, capacity: int) -> None:
        if self._packed is not None:
            self._packed.compact(keep, capacity)
            self._state.capacity = capacity  # (its columns were dropped when it was packed)
        else:
            self._state.compact(keep, capacity)

    def reset(self, rows) -> None:
        if self._packed is None:
            self._state.arrays[self.plan.env.seen][rows] = False
            return
        _, start, _ = self._packed.layout.columns[self.plan.env.seen]
        self._packed.B[rows, start] = False

    def state_bytes(self) -> int:
        packed = self._packed.nbytes() if self._packed is not None else 0
        return packed + self._state.nbytes()

    def columns(self) -> State:
        if self._packed is not None:
            self._packed.to_columns(self._state)
            self._packed = None
        return self._state

    def snapshot(self, rows: np.ndarray) -> list:
        return self._state.rows(rows) if self._packed is None else self._packed.rows(rows)

    def restore(self, columns: list, capacity: int) -> None:
        """The columns are the live form until the next tick packs them."""
        self._state = State.restored(self.plan.layout, columns, capacity)
        self._packed = None

    def tick(self, rows, fields, shapes, step, t, episode, reset) -> Feedback:
        kernel = self._kernel_for(shapes)
        if self._packed is None:  # the packed form is the live one from now on, and the
            self._packed = PackedState.of_columns(self.plan, kernel.layout, self._state)
            self._state.drop_columns()  # columns dropped (no second copy; `columns` remakes)
        n = len(step)
        if reset is None:
            reset = self._no_reset.get(n)
            if reset is None:
                reset = self._no_reset[n] = np.zeros(n, dtype=bool)
        args = kernel.arguments_of(fields, n)
        packed = self._packed
        kept = (packed.F[rows], packed.I[rows], packed.B[rows]) if kernel.graded else None
        try:
            return kernel.run(packed, rows, rows, args, step, _NO_T if t is None else t,
                              episode, reset)  # fmt: skip
        except EvaluationError:  # (an overflow: the rows as they were, as the contract has)
            packed.F[rows], packed.I[rows], packed.B[rows] = kept
            raise


_NO_T = np.zeros(0)  # no timestamps: the kernel takes step x dt
_KERNELS_KEPT = 16  # kernels kept for the sets of field shapes seen last


def _check_reshaped(plan: Plan, packed: PackedState, layout) -> None:
    """EvaluationError where another layout would change the shape of a history that holds
    values (another environment's): the tick's samples do not fit it. A history only ever
    NaN (its field missing so far) takes the new shape."""
    for slot, (matrix, start, shape) in packed.layout.columns.items():
        if layout.columns[slot][2] == shape or matrix != "F":
            continue
        width = int(np.prod(shape, dtype=np.int64))
        if not np.isnan(packed.F[:, start : start + width]).all():
            key = plan.layout.specs[slot].key
            raise EvaluationError(
                f"{key.owner} {key.name!r} holds values of shape {list(shape)}, this sample's "
                f"are {list(layout.columns[slot][2])} (declare the field's shape in [fields])"
            )


class Kernel:
    """One model's compiled tick, for one set of field shapes."""

    def __init__(self, plan: Plan, field_shapes: dict, progress=None):
        generator = Generator(plan, field_shapes)  # Unsupported: the reason it cannot
        self.plan = plan
        self.source = generator.generate()
        self.layout = generator.packed
        self.out = generator.out
        self.fields = generator.fields
        self.field_shapes = {k: tuple(field_shapes[k]) for k in self.fields}
        self.key = hashlib.sha256((self.source + _versions()).encode()).hexdigest()[:24]
        out = self.out
        outputs = [(sol, o) for sol in plan.solutions for o in sol.outputs]
        self._names = [  # per output: its names, value, and a graded value's column
            (sol.name, o.condition, o.value, out.f_graded(k) if o.rank == 0 else None)
            for k, (sol, o) in enumerate(outputs)
        ]
        self._intervals = [(kind, name, k) for k, (kind, name) in enumerate(out.intervals)]
        self.graded = [names for names in self._names if names[3] is not None]
        self._graded_columns = [k for k, names in enumerate(self._names) if names[3] is not None]
        # (for one row's lists: which active column is a situation, and each one's name)
        self._interval_names = [(kind == "situation", name) for kind, name in out.intervals]
        self._nan_fields: dict = {}
        self._widths = (out.f_width, out.i_width, out.b_width)
        self._b_fired, self._b_events, self._b_active = out.b_fired, out.b_events, out.b_active
        self._f_closed = out.f_closed
        self.compile_seconds, self.cached = self._load(progress)

    def _load(self, progress) -> tuple[float, bool]:
        folder = cache_dir() / "kernels"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"tick_{self.key}.py"
        if not path.exists() or path.read_text() != self.source:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(self.source)
            tmp.replace(path)
        cached = any((folder / "__pycache__").glob(f"tick_{self.key}*.nbi"))
        name = f"cep_supervisor_tick_{self.key}"
        module = sys.modules.get(name)
        if module is None:  # (numba's cache finds the kernel's globals by its module's name)
            spec = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            spec.loader.exec_module(module)
        self.kernel = module.tick
        if progress is not None and not cached:
            progress(f"compiling the model {self.plan.model.name!r} (cached after the first time)")
        started = time.perf_counter()
        self._call(np.zeros(0, dtype=np.int64), PackedState(self.plan, self.layout, 1),
                   self.arguments_of({}, 0),
                   np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64),
                   np.zeros(0, dtype=bool))  # fmt: skip
        return time.perf_counter() - started, cached

    def arguments_of(self, fields: Mapping, n: int) -> list:
        """The kernel's field arguments from checked float64 batch arrays: a missing field is
        missing data (NaN), a strided one is copied."""
        args = []
        for name in self.fields:
            value = fields.get(name)
            if value is None:
                value = self._missing(name, n)
            elif not value.flags.c_contiguous:
                value = np.ascontiguousarray(value)
            args.append(value)
        return args

    def _call(self, rows, packed, args, step, t, episode, reset):
        n = len(rows)
        of = np.zeros((n, self._widths[0]))
        oi = np.zeros((n, self._widths[1]), dtype=np.int8)
        ob = np.zeros((n, self._widths[2]), dtype=bool)
        self.kernel(rows, packed.F, packed.I, packed.B, *args, step, t, episode, reset, of, oi, ob)
        return of, oi, ob

    def _missing(self, name: str, n: int) -> np.ndarray:
        """NaN in every sample (read only, so kept for the next tick that lacks the field)."""
        value = self._nan_fields.get((name, n))
        if value is None:
            value = self._nan_fields[(name, n)] = np.full((n, *self.field_shapes[name]), np.nan)
        return value

    def run(self, packed: PackedState, rows, env, args, step, t, episode, reset) -> Feedback:
        """One tick over the engine rows `rows` (an int64 array); `args` the kernel's fields
        (`fields`, in order: C-contiguous float64 batch arrays), the rest float64 and int64
        arrays of the batch. The conditions that fired and the events are made into lists
        only if asked for."""
        of, oi, ob = self._call(rows, packed, args, step, t, episode, reset)
        for sol, condition, _, column in self.graded:  # (written where it fired)
            over = np.isinf(of[:, column])
            if over.any():
                raise overflow(sol, condition, of[over, column][0])
        return _KernelFeedback(self, of, oi, ob, env, episode, step, t)

    def _times(self, step, t) -> np.ndarray:
        """Each row's timestamp as the kernel took it: t, or step x dt where there is none."""
        dt = self.plan.model.dt
        if not len(t):
            return step * dt
        return np.where(np.isnan(t), step * dt, t)

    def _fired(self, of, ob) -> list:
        masks = ob[:, self._b_fired : self._b_events]
        entries = []
        for k in np.flatnonzero(masks.any(axis=0)).tolist():
            sol, condition, value, column = self._names[k]
            if column is not None:  # graded: each row's value
                value = of[:, column]
            entries.append((sol, condition, value, masks[:, k]))
        return entries

    def _events(self, of, ob, tick_info) -> list:
        masks = ob[:, self._b_events : self._b_active]
        c = self._f_closed
        closed_info = (of[:, c], of[:, c + 1], of[:, c + 2])  # the closed episode's
        entries = []
        for k in np.flatnonzero(masks.any(axis=0)).tolist():
            kind, element, name, closing = self.out.events[k]
            entries.append(
                (kind, element, name, masks[:, k], closed_info if closing else tick_info)
            )
        return entries


class _once:  # noqa: N801 - used as a decorator, as functools.cached_property is
    """A property computed when first read and kept in the instance: functools'
    cached_property without the lock Python 3.11's takes on every first read (about a
    microsecond, and a tick's answer has a few of them read)."""

    def __init__(self, func):
        self.func, self.name = func, func.__name__

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.func(obj)
        return value


class _KernelFeedback(Feedback):
    """A compiled tick's answer: its arrays are views of the kernel's three output matrices,
    and its lists of fired conditions, intervals and events are made from them, each when
    first read (a tick costs microseconds here, and most callers read a few)."""

    def __init__(self, executor: Kernel, of, oi, ob, env, episode, step, t):
        self.env, self.episode, self.step = env, episode, step
        self._executor, self._of, self._oi, self._ob, self._t = executor, of, oi, ob, t

    @_once
    def _fired(self) -> list:
        return self._executor._fired(self._of, self._ob)

    @_once
    def _events(self) -> list:
        executor = self._executor
        tick_info = (self.episode, self.step, executor._times(self.step, self._t))
        return executor._events(self._of, self._ob, tick_info)

    @_once
    def _active(self) -> tuple:
        executor = self._executor
        return executor._intervals, _Columns(self._ob, executor._b_active)

    @_once
    def _actions(self) -> int:
        return self._executor.plan.n_actions

    # one row's lists straight from its row of the outputs: what the base class makes from
    # every column's mask, the same lists, in a few microseconds (most callers judge one
    # sample a tick: the ROS 2 node, lock-step agents, a replay of one environment)
    def fired(self, i: int) -> list[dict]:
        executor = self._executor
        row = self._ob[i, executor._b_fired : executor._b_events]
        out = []
        for k in np.flatnonzero(row).tolist():
            sol, condition, value, column = executor._names[k]
            if column is not None:  # graded: this row's value
                value = float(self._of[i, column])
            out.append({"solution": sol, "condition": condition, "value": value})
        return out

    def active(self, i: int) -> dict[str, list[str]]:
        executor = self._executor
        names = executor._interval_names
        start = executor._b_active
        situations, steps = [], []
        for k in np.flatnonzero(self._ob[i, start : start + len(names)]).tolist():
            situation, name = names[k]
            (situations if situation else steps).append(name)
        return {"situations": situations, "steps": steps}

    # a tick's lists for every row: one per distinct row of the outputs' masks (the rows of
    # a fleet share a few), found in one pass over the matrix rather than a pass per column
    def fired_table(self) -> tuple[list[list[dict]], np.ndarray]:
        executor = self._executor
        masks = self._ob[:, executor._b_fired : executor._b_events]
        if executor._graded_columns and masks[:, executor._graded_columns].any():
            return super().fired_table()  # (graded values differ from row to row)
        return distinct_rows(masks, self.fired)

    def active_table(self) -> tuple[list[dict[str, list[str]]], np.ndarray]:
        start = self._executor._b_active
        return distinct_rows(
            self._ob[:, start : start + len(self._executor._interval_names)], self.active
        )

    def event_columns(self, skip: tuple[str, ...] = ()):
        if len(self.reward) != 1:
            return super().event_columns(skip)
        executor = self._executor
        row = self._ob[0, executor._b_events : executor._b_active]
        rows, kinds, elements, names, episodes, steps, times = [], [], [], [], [], [], []
        tick = None
        for k in np.flatnonzero(row).tolist():
            kind, element, name, closing = executor.out.events[k]
            if kind in skip:
                continue
            if closing:  # the closed episode's number, end step and time
                c = executor._f_closed
                episode, step, t = self._of[0, c : c + 3].tolist()
            else:
                if tick is None:
                    times_of = executor._times(self.step, self._t)
                    tick = (int(self.episode[0]), int(self.step[0]), float(times_of[0]))
                episode, step, t = tick
            rows.append(0)
            kinds.append(kind)
            elements.append(element)
            names.append(name)
            episodes.append(int(episode))
            steps.append(int(step))
            times.append(float(t))
        return rows, kinds, elements, names, episodes, steps, times

    @_once
    def reward(self):
        return self._of[:, 0]

    @_once
    def has_reward(self):
        return self._ob[:, 0]

    @_once
    def shaping(self):
        out = self._executor.out
        return self._of[:, out.f_shaping] if out.shaping else None

    @_once
    def terminate(self):
        return self._oi[:, 0]

    @_once
    def hint(self):
        return self._oi[:, 1 : 1 + self._actions]

    @_once
    def correction(self):
        return self._of[:, 1 : 1 + self._actions]

    @_once
    def corrected(self):
        return self._ob[:, 1 : 1 + self._actions]


class _Columns:
    """Column `offset + k` of a matrix as item k: each interval's active mask, for Feedback."""

    __slots__ = ("matrix", "offset")

    def __init__(self, matrix: np.ndarray, offset: int):
        self.matrix, self.offset = matrix, offset

    def __getitem__(self, k: int) -> np.ndarray:
        return self.matrix[:, self.offset + k]
