"""The compiled executor: a model's tick generated from its plan (`codegen.py`), compiled by
numba, cached on disk, and run in place on the packed state (docs/architecture.md).

The packed state holds the numpy executor's columns, one column range per slot in one float64,
one int64 and one bool matrix, so that a tick of either executor can follow a tick of the
other (`PackedState.of_columns`, `to_columns`). The kernel's source is written to the cache
(`~/.cache/cep-supervisor/kernels`, or `$CEP_SUPERVISOR_CACHE`), named by the hash of itself and
of the versions that compile it, and numba caches its machine code beside it: a model compiles
once per machine, and a later start loads it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from ..feedback import Feedback
from ..plan import Plan
from .codegen import CODEGEN_VERSION, Generator, Unsupported

__all__ = ["CompiledExecutor", "PackedState", "Unsupported", "cache_dir"]


def cache_dir() -> Path:
    """Where compiled kernels are kept: $CEP_SUPERVISOR_CACHE, else the user's cache."""
    given = os.environ.get("CEP_SUPERVISOR_CACHE")
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "cep-supervisor"


def _versions() -> str:
    import llvmlite
    import numba

    from ... import __version__

    return "|".join(
        [
            f"cep-supervisor {__version__}",
            f"codegen {CODEGEN_VERSION}",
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

    def nbytes(self) -> int:
        return self.F.nbytes + self.I.nbytes + self.B.nbytes


class CompiledExecutor:
    """One model's compiled tick, for one set of field shapes."""

    name = "compiled"

    def __init__(self, plan: Plan, field_shapes: dict, progress=None):
        generator = Generator(plan, field_shapes)  # Unsupported: the reason it cannot
        self.plan = plan
        self.source = generator.generate()
        self.layout = generator.packed
        self.out = generator.out
        self.fields = generator.fields
        self.field_shapes = {k: tuple(field_shapes[k]) for k in self.fields}
        self.key = hashlib.sha256((self.source + _versions()).encode()).hexdigest()[:24]
        self.compile_seconds, self.cached = self._load(progress)
        out = self.out
        self._names = [
            (sol.name, o.condition, o.value, o.rank == 0)
            for sol in plan.solutions
            for o in sol.outputs
        ]
        self._intervals = [(kind, name, k) for k, (kind, name) in enumerate(out.intervals)]
        self._nan_fields: dict = {}
        self._rows: dict[int, np.ndarray] = {}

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
        self._call(np.zeros(0, dtype=np.int64), PackedState(self.plan, self.layout, 1), {},
                   np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64),
                   np.zeros(0, dtype=bool))  # fmt: skip
        return time.perf_counter() - started, cached

    def _call(self, rows, packed, fields, step, t, episode, reset):
        n = len(rows)
        out = self.out
        of = np.zeros((n, out.f_width))
        oi = np.zeros((n, out.i_width), dtype=np.int8)
        ob = np.zeros((n, out.b_width), dtype=bool)
        args = []
        for name in self.fields:
            value = fields.get(name)
            if value is None:  # missing from these samples: missing data
                key = (name, n)
                value = self._nan_fields.get(key) if n else None
                if value is None:
                    value = np.full((n, *self.field_shapes[name]), np.nan)
                    if n:
                        self._nan_fields[key] = value
            elif not value.flags.c_contiguous:
                value = np.ascontiguousarray(value)
            args.append(value)
        self.kernel(rows, packed.F, packed.I, packed.B, *args, step, t, episode, reset, of, oi, ob)
        return of, oi, ob

    def run(self, packed: PackedState, rows, env, fields, step, t, episode, reset) -> Feedback:
        """One tick over the engine rows `rows` (an int64 array); inputs as the numpy
        executor's, float64 and int64 arrays of the batch."""
        of, oi, ob = self._call(rows, packed, fields, step, t, episode, reset)
        out, A = self.out, self.plan.n_actions
        tick_info = (episode, step, t)
        closed_info = (of[:, out.f_closed], of[:, out.f_closed + 1], of[:, out.f_closed + 2])
        fired_masks = ob[:, out.b_fired : out.b_events]
        event_masks = ob[:, out.b_events : out.b_active]
        names, graded = self._names, out.graded

        def fired():
            entries = []
            for k in np.flatnonzero(fired_masks.any(axis=0)).tolist():
                sol, condition, value, is_graded = names[k]
                if is_graded:
                    value = of[:, out.f_graded(k)]
                entries.append((sol, condition, value, fired_masks[:, k]))
            return entries

        def events():
            table = out.events
            entries = []
            for k in np.flatnonzero(event_masks.any(axis=0)).tolist():
                kind, element, name, closing = table[k]
                info = closed_info if closing else tick_info
                entries.append((kind, element, name, event_masks[:, k], info))
            return entries

        del graded
        return Feedback(
            env=env,
            episode=episode,
            step=step,
            reward=of[:, 0],
            has_reward=ob[:, 0],
            terminate=oi[:, 0],
            hint=oi[:, 1 : 1 + A],
            correction=of[:, 1 : 1 + A],
            corrected=ob[:, 1 : 1 + A],
            fired=fired,
            active=(self._intervals, ob[:, out.b_active :].T),
            events=events,
        )
