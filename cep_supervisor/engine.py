"""The supervisor engine: the three levels of SPEC 3, vectorised over a batch of environments.

`Supervisor.step` takes one sample per environment of the batch and returns one `Feedback`.
All per-environment state (observation lifecycles, intervals, counters, histories) lives in
numpy arrays with a leading environment dimension; a tick is a fixed sequence of array
operations whatever the number of environments. Order within a tick (SPEC 4.2): episode
boundaries, observations, situations, steps, diagnosis.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache
from typing import NamedTuple

import numpy as np

from . import ir
from . import trajectory as T
from .feedback import Feedback
from .kernels import Compiler, EvaluationError
from .kernels import count_nonzero as _count
from .model import Model, load_model

NAN = np.nan
_TERM_SUCCESS, _TERM_FAILURE = 1, 2


class _State:
    """Per-environment arrays, grown on demand; a tick works on the rows of its batch."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.arrays: dict[str, np.ndarray] = {}
        self.fill: dict[str, object] = {}

    def add(self, name: str, fill, dtype, shape: tuple = ()) -> None:
        self.arrays[name] = np.full((self.capacity,) + shape, fill, dtype=dtype)
        self.fill[name] = fill

    def grow(self, capacity: int) -> None:
        if capacity <= self.capacity:
            return
        for key, arr in self.arrays.items():
            bigger = np.full((capacity,) + arr.shape[1:], self.fill[key], dtype=arr.dtype)
            bigger[: self.capacity] = arr
            self.arrays[key] = bigger
        self.capacity = capacity

    def gather(self, rows) -> dict[str, np.ndarray]:
        """The rows' arrays: the state's own for all rows (None), else copies."""
        if rows is None:
            return dict(self.arrays)
        return {k: _take(v, rows) for k, v in self.arrays.items()}

    def scatter(self, rows, local: dict[str, np.ndarray]) -> None:
        if rows is None:
            self.arrays.update(local)
        else:
            for k, v in local.items():
                self.arrays[k][rows] = v


def _take(arr: np.ndarray, rows) -> np.ndarray:
    """A copy of the rows (a slice or indices) of a state array."""
    return arr[rows].copy() if type(rows) is slice else arr[rows]


class _IntervalKeys(NamedTuple):
    active: str
    start: str
    end: str
    start_t: str
    end_t: str


@cache
def _interval_keys(kind: str, name: str) -> _IntervalKeys:
    """The state keys of an interval of step or situation `name`."""
    return _IntervalKeys(*(f"{kind}:{name}:{k}" for k in _IntervalKeys._fields))


def _batch(x, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.full(n, x) if x.ndim == 0 else x


_HISTORIES = ("lag:", "first:", "path:")  # state keys of the per-episode histories


@cache
def _path_keys(obs: str, step: str) -> dict[str, str]:
    """The state keys of the running sums of a FUZZY observation's path during a step."""
    return {stat: f"path:{obs}:{step}:{stat}" for stat in T.STAT_SHAPES}


class _ObsPlan(NamedTuple):
    name: str
    present: object  # kernel: mask where present this tick; None: present in every sample
    limit: int  # ticks it may stay pending
    exists: str  # state keys
    pend: str
    just_new: str


class _ElementPlan(NamedTuple):
    kind: str
    name: str
    keys: _IntervalKeys
    gates: tuple | None  # steps: active keys of the situations that gate it
    start_parts: tuple  # the kernels an inactive element must pass to start, in order
    stop_parts: tuple  # the kernels of which one ends an active element


class _OutputPlan(NamedTuple):
    """One way a condition can fire: its reward (when satisfied) or its penalty (violated)."""

    condition: str
    value: float
    rank: int  # consolidation order of `value`
    kernel: object
    once: str | None  # state key of the "already given" flag for mode "once"
    terminate: int


class _CorrectionPlan(NamedTuple):
    key: str  # state key of the consecutive-tick count
    when: object
    for_ticks: int


class _SolutionPlan(NamedTuple):
    name: str
    situation: str  # active key of its situation
    step: str  # active key of its step
    both: str  # state key: were both active on the previous tick
    outputs: list
    corrections: list


class _Tick:
    """What kernels see during one tick: the batch's fields, time, intervals and caches."""

    __slots__ = (
        "n",
        "rows",
        "fields",
        "clean",
        "shapes",
        "step",
        "t",
        "ep_tick",
        "cache",
        "unknown_mask",
        "local",
        "prev",
        "state",
        "_observer_cache",
        "observers",
        "first_tick",
        "any_first_tick",
        "rows_are_all",
        "trajectories",
        "epsilon",
    )

    def field(self, name: str) -> np.ndarray:
        value = self.clean.get(name)
        if value is not None:
            return value
        value = self.fields.get(name)
        if value is None:
            shape = self.shapes.get(name)
            # a field missing from the samples is missing data (a scalar if never seen)
            value = np.full((self.n,) + (shape or ()), NAN)
        else:
            inf = np.isinf(value)
            if inf.any():
                value = np.where(inf, NAN, value)
        self.clean[name] = value
        return value

    def point(self, kind: str, element: str, which: str, seconds: bool, prev: bool):
        src = self.prev if prev else self.local
        keys = _interval_keys(kind, element)
        if which == "start":
            return src[keys.start_t if seconds else keys.start]
        active = src[keys.active]
        if seconds:
            return np.where(active, self.t, src[keys.end_t])
        return np.where(active, self.step + 1.0, src[keys.end])

    def history(self, key: str, shape: tuple) -> np.ndarray:
        """This batch's rows of a per-environment history array (NaN until written; reset to
        NaN at every episode boundary), created on first use once its shape is known."""
        value = self.local.get(key)
        if value is None or value.shape[1:] != shape:
            self.state.add(key, NAN, np.float64, shape)
            arr = self.state.arrays[key]
            value = self.local[key] = arr if self.rows_are_all else _take(arr, self.rows)
        return value

    def lag(self, key: str, k: int, x):
        """x as it was k ticks ago in this episode (NaN before): a shift register per row."""
        x = _batch(x, self.n)
        hist = self.history(key, (k,) + x.shape[1:])
        self.local[key] = np.concatenate((hist[:, 1:], x[:, None]), axis=1)
        return hist[:, 0]

    def first(self, key: str, x):
        """x at the episode's first tick."""
        x = _batch(x, self.n)
        kept = self.history(key, x.shape[1:])
        if self.any_first_tick:
            mask = self.first_tick.reshape((-1,) + (1,) * (x.ndim - 1))
            kept = self.local[key] = np.where(mask, x, kept)
        return kept

    def observer_values(self, obs: str) -> Mapping[str, np.ndarray]:
        values = self._observer_cache.get(obs)
        if values is None:
            values = self._observer_cache[obs] = self.observers[obs](self.fields, self.n)
        return values

    def trajectory(self, node, obs: str, step: str, arc, fuzzy):
        """Known-true and known-false masks of a trajectory constraint (computed once)."""
        found = self.trajectories.get(node)
        if found is None:
            path = self.trajectories.get((obs, step))
            if path is None:  # the fit of a path, shared by every constraint on it
                stats = {k: self.local[key] for k, key in _path_keys(obs, step).items()}
                path = self.trajectories[(obs, step)] = T.features(stats, self.epsilon[obs])
            found = self.trajectories[node] = T.evaluate(path, arc, fuzzy)
        return found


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
        self._state = _State(max(1, int(n_envs)))
        self._compile()
        self._init_state()
        self._full_rows = np.arange(self._state.capacity)

    @property
    def n_envs(self) -> int:
        return self._state.capacity

    # ------------------------------------------------------------------------------- compile
    def _compile(self) -> None:
        """Kernels for every constraint, and the state keys of every element, computed once."""
        m = self.model
        props = {
            (o.name, p): node for o in m.observations.values() for p, node in o.properties.items()
        }
        roots: list[ir.Node] = [o.present for o in m.observations.values() if o.present]
        for el in (*m.situations.values(), *m.steps.values()):
            roots += [n for n in (el.start, el.general, el.end) if n is not None]
        for sol in m.solutions:
            roots += [c.constraint for c in sol.conditions] + [c.when for c in sol.corrections]
        self._kc = kc = Compiler(roots, props)

        def T(node):
            return None if node is None else kc.truth(node, "T")

        def F(node):
            return None if node is None else kc.truth(node, "F")

        self._obs = [
            _ObsPlan(
                o.name,
                T(o.present),
                o.pending,
                *(f"obs:{o.name}:{k}" for k in ("exists", "pend", "just_new")),
            )
            for o in m.observations.values()
        ]
        self._observers = {o.name: o.observer for o in m.observations.values() if o.observer}
        self._elements = {
            kind: [
                _ElementPlan(
                    kind,
                    el.name,
                    _interval_keys(kind, el.name),
                    # a step is interpreted while a situation of its solutions is
                    # active (SPEC 4.2, gating); situations are never gated
                    tuple(
                        _interval_keys("situation", sit).active
                        for sit in sorted({s.situation for s in m.solutions if s.step == el.name})
                    )
                    if kind == "step"
                    else None,
                    # starts where start and general are true and end is false (SPEC 4.2)
                    tuple(k for k in (T(el.start), T(el.general), F(el.end)) if k is not None),
                    # ends where general is false or end is true
                    tuple(k for k in (F(el.general), T(el.end)) if k is not None),
                )
                for el in table.values()
            ]
            for kind, table in (("situation", m.situations), ("step", m.steps))
        }
        self._active_keys = [
            (el.kind, el.name, el.keys.active)
            for kind in ("situation", "step")
            for el in self._elements[kind]
        ]
        # consolidation: every value that can fire, ranked by |v|, a negative above its positive
        values = sorted(
            {
                v
                for s in m.solutions
                for c in s.conditions
                for v in (c.reward, c.penalty)
                if v is not None
            },
            key=lambda v: (abs(v), v < 0),
        )
        rank = {v: i + 1 for i, v in enumerate(values)}
        self._value_of_rank = np.array([0.0] + values)
        term_code = {"success": _TERM_SUCCESS, "failure": _TERM_FAILURE, None: 0}
        self._solutions = []
        for si, sol in enumerate(m.solutions):
            outputs = []
            for ci, c in enumerate(sol.conditions):
                for value, kernel, tag in (
                    (c.reward, T(c.constraint), "rdone"),
                    (c.penalty, F(c.constraint), "pdone"),
                ):
                    if value is not None:
                        once = f"sol:{si}:{ci}:{tag}" if c.mode == "once" else None
                        outputs.append(
                            _OutputPlan(
                                c.name, value, rank[value], kernel, once, term_code[c.terminate]
                            )
                        )
            corrs = [
                _CorrectionPlan(f"sol:{si}:corr:{ki}", T(k.when), k.for_ticks)
                for ki, k in enumerate(sol.corrections)
            ]
            self._solutions.append(
                _SolutionPlan(
                    sol.name,
                    _interval_keys("situation", sol.situation).active,
                    _interval_keys("step", sol.step).active,
                    f"sol:{si}:both",
                    outputs,
                    corrs,
                )
            )
        # corrections in priority order: the solution listed first wins, then the first listed
        self._corr_order = [
            (plan.key, [(comp, h, k.magnitude.get(comp)) for comp, h in k.hint.items()])
            for sol, sp in zip(m.solutions, self._solutions, strict=True)
            for k, plan in zip(sol.corrections, sp.corrections, strict=True)
        ]
        # the paths FUZZY:: observations keep, one per (observation, step) that a solution uses
        self._paths = [
            (obs, step, m.observations[obs].fuzzy_field) for obs, step in sorted(kc.trajectories)
        ]
        self._epsilon = {o.name: o.epsilon for o in m.observations.values()}
        # level II sees intervals as of the previous tick: a snapshot of the state before
        # level II moves it (models that never look need none)
        self._needs_prev = kc.uses_previous_intervals
        # histories (lag, first) must see every tick, whatever is evaluated lazily later
        self._stateful = [kc.num(node) for node in kc.stateful]
        self._n_slots = len(kc.slots)

    def _init_state(self) -> None:
        st = self._state
        st.add("seen", False, bool)
        st.add("episode", -1, np.int64)
        st.add("ep_tick", 0, np.int64)
        st.add("last_step", 0.0, np.float64)
        st.add("last_t", 0.0, np.float64)
        for o in self._obs:
            st.add(o.exists, False, bool)
            st.add(o.pend, 0, np.int64)
            st.add(o.just_new, False, bool)
        for elements in self._elements.values():
            for el in elements:
                st.add(el.keys.active, False, bool)
                for key in el.keys[1:]:
                    st.add(key, NAN, np.float64)
        for obs, step, _ in self._paths:
            for stat, key in _path_keys(obs, step).items():
                st.add(key, 0.0, np.float64, T.STAT_SHAPES[stat])
        for sol in self._solutions:
            st.add(sol.both, False, bool)
            for out in sol.outputs:
                if out.once:
                    st.add(out.once, False, bool)
            for corr in sol.corrections:
                st.add(corr.key, 0, np.int64)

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
        seen = self._state.arrays["seen"]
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
        events: list = []

        # -- episode boundaries: close everything of the old episode, start fresh
        fresh = (episode != L["episode"]) | ~L["seen"]
        if reset is not None:
            fresh |= reset
        if _count(fresh):
            self._close_episodes(L, fresh, events)
        # the state keeps its own copies: a tick of all rows hands the state its arrays, the
        # caller's and the Feedback's among them, which a later tick of some rows writes into
        L["episode"] = episode.copy() if rows is None else episode
        L["seen"] = np.ones(n, dtype=bool)

        ctx = _Tick()
        ctx.n = n
        ctx.rows = rows
        ctx.fields = field_arrays
        ctx.clean = {}
        ctx.shapes = self._shapes
        ctx.step = step
        ctx.t = t
        ctx.ep_tick = L["ep_tick"]
        ctx.cache = [None] * self._n_slots
        ctx.unknown_mask = {}
        ctx.local = L
        ctx.state = st
        ctx._observer_cache = {}
        ctx.observers = self._observers
        ctx.first_tick = L["ep_tick"] == 0
        ctx.any_first_tick = _count(ctx.first_tick)
        ctx.rows_are_all = rows is None
        ctx.trajectories = {}
        ctx.epsilon = self._epsilon
        ev_info = (episode, step, t)

        for kernel in self._stateful:
            kernel(ctx)
        self._observations(ctx, L, events, ev_info)
        # intervals as of the end of the previous tick, for level II
        ctx.prev = dict(L) if self._needs_prev else None
        self._intervals(ctx, L, "situation", events, ev_info)
        self._intervals(ctx, L, "step", events, ev_info)
        self._record_paths(ctx, L)
        fb = self._diagnose(ctx, L, env, episode, step)
        fb._events = events
        if new_shapes:
            self._shapes.update(new_shapes)

        L["ep_tick"] = L["ep_tick"] + 1
        L["last_step"] = step.copy() if rows is None else step
        L["last_t"] = t.copy() if rows is None else t
        st.scatter(rows, L)
        return fb

    def _grow(self, capacity: int) -> None:
        capacity = max(capacity, 2 * self._state.capacity)
        self._state.grow(capacity)
        self._full_rows = np.arange(capacity)

    def _close_episodes(self, L: dict, fresh: np.ndarray, events: list) -> None:
        """Episode boundary: `end` for every open interval and observation, then a clean slate."""
        old = (L["episode"], L["last_step"] + 1.0, L["last_t"])
        was_seen = fresh & L["seen"]
        for kind in ("step", "situation"):
            for el in self._elements[kind]:
                events.append(("end", kind, el.name, was_seen & L[el.keys.active], old))
        for o in self._obs:
            events.append(("end", "observation", o.name, was_seen & L[o.exists], old))
        fill = self._state.fill
        rows = np.flatnonzero(fresh)
        for key in L:
            if key in ("episode", "seen"):
                continue
            if key.startswith(_HISTORIES):  # engine-owned, never shared: reset in place
                L[key][rows] = fill[key]
            else:  # may be shared with a Feedback or the caller: copy, then reset
                arr = L[key] = L[key].copy()
                arr[rows] = fill[key]

    def _observations(self, ctx: _Tick, L: dict, events: list, ev_info) -> None:
        """Level I: presence, the pending limit and the lifecycle events of each observation."""
        n = ctx.n
        for o in self._obs:
            exists = L[o.exists]
            if o.present is None:  # present in every sample
                new = ~exists
                events.append(("new", "observation", o.name, new, ev_info))
                events.append(("update", "observation", o.name, exists, ev_info))
                L[o.exists] = np.ones(n, dtype=bool)
                L[o.just_new] = new.copy()  # the event keeps `new`: the state must not share it
                continue
            p = o.present(ctx)
            pend = L[o.pend]
            n_present = _count(p)
            if n_present == n and _count(exists) == n and not _count(pend):
                # the steady state: tracked before, tracked now
                events.append(("update", "observation", o.name, p, ev_info))
                L[o.just_new] = ~p
                continue
            just_new = L[o.just_new]
            new = p & ~exists
            miss = exists & ~p
            was_pending = pend > 0
            cancel = miss & just_new
            ended = miss & ~just_new & (pend >= o.limit)
            going_pending = miss & ~just_new & ~was_pending & ~ended
            events.append(("new", "observation", o.name, new, ev_info))
            events.append(("update", "observation", o.name, p & exists & ~was_pending, ev_info))
            events.append(("continue", "observation", o.name, p & was_pending, ev_info))
            events.append(("pending", "observation", o.name, going_pending, ev_info))
            events.append(("cancel", "observation", o.name, cancel, ev_info))
            events.append(("end", "observation", o.name, ended, ev_info))
            L[o.pend] = (pend + 1) * (miss & ~cancel & ~ended)
            L[o.exists] = (exists & ~cancel & ~ended) | new
            L[o.just_new] = new.copy()  # (as above)
            if n_present != n:
                ctx.unknown_mask[o.name] = np.where(p, 0.0, NAN)

    def _intervals(self, ctx: _Tick, L: dict, kind: str, events: list, ev_info) -> None:
        """Level II: start and end the intervals of every step or situation."""
        n = ctx.n
        step, t = ctx.step, ctx.t
        for el in self._elements[kind]:
            keys = el.keys
            active = L[keys.active]
            gate = None
            if el.gates is not None:
                gate = L[el.gates[0]] if el.gates else np.zeros(n, dtype=bool)
                for key in el.gates[1:]:
                    gate = gate | L[key]
            n_active = _count(active)
            act = deact = None
            if n_active < n:
                act = ~active if gate is None else ~active & gate
                for part in el.start_parts:
                    if not _count(act):  # nothing can start: skip the rest
                        break
                    act = act & part(ctx)
            if n_active:
                stop = None if gate is None else ~gate
                for part in el.stop_parts:
                    value = part(ctx)
                    stop = value if stop is None else stop | value
                if stop is not None:
                    deact = active & stop
            if act is not None and _count(act):
                L[keys.start] = np.where(act, step, L[keys.start])
                L[keys.start_t] = np.where(act, t, L[keys.start_t])
                events.append(("start", kind, el.name, act, ev_info))
                active = active | act
            if deact is not None and _count(deact):
                L[keys.end] = np.where(deact, step, L[keys.end])
                L[keys.end_t] = np.where(deact, t, L[keys.end_t])
                events.append(("end", kind, el.name, deact, ev_info))
                active = active & ~deact
            L[keys.active] = active

    def _diagnose(self, ctx: _Tick, L: dict, env, episode, step) -> Feedback:
        """Level III: conditions, consolidation and corrections for every active solution."""
        n = ctx.n
        acc = np.zeros(n, dtype=np.int64)
        failure = success = None
        fired = []
        hinted = {}
        for sol in self._solutions:
            situation, prev = L[sol.situation], L[sol.both]
            if not _count(situation) and not _count(prev):
                # all False: nothing to evaluate, nothing closing (a new array: state arrays
                # are never shared between keys, since a batch of some rows writes in place)
                L[sol.both] = np.zeros(n, dtype=bool)
                continue
            both = situation & L[sol.step]
            L[sol.both] = both
            evaluated = both | prev  # active, or closing on this tick
            opened = both & ~prev
            for out in sol.outputs:
                mask = evaluated & out.kernel(ctx)
                if out.once:
                    done = L[out.once] & ~opened
                    mask = mask & ~done
                    L[out.once] = done | mask
                if not _count(mask):
                    continue
                fired.append((sol.name, out.condition, out.value, mask))
                acc = np.maximum(acc, mask * out.rank)
                if out.terminate == _TERM_FAILURE:
                    failure = mask if failure is None else failure | mask
                elif out.terminate == _TERM_SUCCESS:
                    success = mask if success is None else success | mask
            for corr in sol.corrections:
                count = (L[corr.key] + 1) * (both & corr.when(ctx))
                L[corr.key] = count
                mask = count >= corr.for_ticks
                if _count(mask):
                    hinted[corr.key] = mask
        terminate = np.zeros(n, dtype=np.int8)
        if success is not None:
            terminate[success] = _TERM_SUCCESS
        if failure is not None:
            terminate[failure] = _TERM_FAILURE
        hint = np.zeros((n, self.n_actions), dtype=np.int8)
        correction = np.zeros((n, self.n_actions), dtype=np.float64)
        corrected = np.zeros((n, self.n_actions), dtype=bool)
        # a batch of all rows works on the state's own arrays, which a later batch of some
        # rows writes into in place: the Feedback keeps copies of the intervals it reports
        active = {key: L[key].copy() for *_, key in self._active_keys} if ctx.rows_are_all else L
        for key, components in reversed(self._corr_order):  # so that the first listed wins
            mask = hinted.get(key)
            if mask is None:
                continue
            for comp, h, mag in components:
                hint[mask, comp] = h
                correction[mask, comp] = 0.0 if mag is None else h * mag
                corrected[mask, comp] = mag is not None
        return Feedback(
            env=env,
            episode=episode,
            step=step,
            reward=self._value_of_rank[acc],
            has_reward=acc > 0,
            terminate=terminate,
            hint=hint,
            correction=correction,
            corrected=corrected,
            fired=fired,
            active=(self._active_keys, active),
            events=[],
        )

    def _record_paths(self, ctx: _Tick, L: dict) -> None:
        """Append this tick's point to the path of every FUZZY observation during its step;
        a step interval that started this tick starts a new path."""
        for obs, step, field in self._paths:
            interval = _interval_keys("step", step)
            active = L[interval.active]
            if not _count(active):
                continue
            keys = _path_keys(obs, step)
            stats = {k: L[key] for k, key in keys.items()}
            restart = active & (L[interval.start] == ctx.step)  # the interval began this tick
            stats = T.add_points(stats, ctx.field(field), active, restart)
            for k, key in keys.items():
                L[key] = stats[k]
