"""The plan a model compiles to: what an executor evaluates, tick by tick, and the state it
keeps (docs/architecture.md).

A plan is data: the observations with their presence and pending limit, the steps and
situations with their start/general/end constraints and gates, the solutions with the ways
each condition can fire and the corrections, the trajectory paths and the histories, all as
IR nodes (`cep_supervisor.lang.ir`), and the state layout: one integer slot per column
(`state.py`). The numpy executor (`executor.py`) runs it; another executor can be generated
from the same plan, keeping the same columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..lang import ir
from ..lang.model import Model
from . import trajectory as T
from .state import StateKey, StateLayout

TERM_NONE, TERM_SUCCESS, TERM_FAILURE = 0, 1, 2
TERMINATE_CODES = {None: TERM_NONE, "success": TERM_SUCCESS, "failure": TERM_FAILURE}


@dataclass(frozen=True)
class EnvSlots:
    """Per environment: whether a sample was seen, its episode, ticks into the episode, and
    the previous sample's step and timestamp."""

    seen: int
    episode: int
    ep_tick: int
    last_step: int
    last_t: int


@dataclass(frozen=True)
class ObservationPlan:
    name: str
    present: ir.Node | None  # present where known true; None: in every sample
    pending: int  # ticks it may stay missing before it ends
    exists: int  # slots
    pend: int
    just_new: int


@dataclass(frozen=True)
class IntervalSlots:
    active: int
    start: int  # ticks
    end: int
    start_t: int  # seconds
    end_t: int


@dataclass(frozen=True)
class ElementPlan:
    """A step or a situation: it starts where `start` and `general` are known true and `end`
    known false, and ends where `general` is known false or `end` known true."""

    kind: str  # "step" | "situation"
    name: str
    start: ir.Node | None
    general: ir.Node | None
    end: ir.Node | None
    slots: IntervalSlots
    gates: tuple[int, ...] | None  # steps: active slots of the situations whose solutions
    # have this step (interpreted only while one of them is active); situations: None


@dataclass(frozen=True)
class OutputPlan:
    """One way a condition fires: its reward where its constraint is known true, or its
    penalty where known false; a graded one only where its value is known and finite."""

    condition: str
    constraint: ir.Node
    satisfied: bool  # True: the reward (fires where true); False: the penalty (where false)
    value: float | ir.Node  # a number, or (graded) an expression evaluated where it fires
    rank: int  # consolidation order of a number (values_by_rank[rank] == value); graded: 0
    once: int | None  # slot of "already given in this solution interval" (mode "once")
    terminate: int  # TERM_NONE, TERM_SUCCESS or TERM_FAILURE


@dataclass(frozen=True)
class CorrectionPlan:
    name: str
    when: ir.Node
    for_ticks: int
    count: int  # slot: consecutive evaluated ticks on which `when` held
    hint: tuple[tuple[int, int], ...]  # (action component, -1 | +1)
    magnitude: tuple[tuple[int, float], ...]  # (action component, magnitude)


@dataclass(frozen=True)
class SolutionPlan:
    name: str  # "Situation/Step"
    situation: int  # active slot of its situation
    step: int  # active slot of its step
    both: int  # slot: were both active on the previous tick
    outputs: tuple[OutputPlan, ...]
    corrections: tuple[CorrectionPlan, ...]


@dataclass(frozen=True)
class ShapingPlan:
    """A potential: each tick adds `gamma * Phi(now) - Phi(previous tick)` to the reward
    (docs/language.md, "Shaping"). `Phi(now)` is 0 outside its solution (`active`: the slot
    of "its situation and step are both active"; None for the model's own: every tick) and
    on a tick that ends the episode; a non-finite one is missing (nothing added, `previous`
    kept). `previous` is NaN at an episode's first tick, so that it adds nothing."""

    name: str  # "" for the model's own, else its solution's
    potential: ir.Node
    gamma: float
    active: int | None
    previous: int  # slot: Phi of the last tick it was known in this episode


@dataclass(frozen=True)
class PathPlan:
    """The path of a FUZZY observation's field during the intervals of one step, kept as
    running sums (`trajectory.py`)."""

    observation: str
    step: str
    field: str
    epsilon: float
    interval: IntervalSlots  # the step's
    stats: tuple[tuple[str, int], ...]  # (statistic, slot)


@dataclass(frozen=True)
class HistoryPlan:
    """A `lag` or `first`: it records every tick of the episode, whatever reads it."""

    node: ir.Node
    slot: int


@dataclass(frozen=True)
class Plan:
    model: Model
    layout: StateLayout
    env: EnvSlots
    properties: dict  # (observation, property) -> its expression
    observers: dict  # observation -> Python observer
    observations: tuple[ObservationPlan, ...]
    situations: tuple[ElementPlan, ...]
    steps: tuple[ElementPlan, ...]
    solutions: tuple[SolutionPlan, ...]
    shaping: tuple[ShapingPlan, ...]  # none: the feedback carries no `shaping`
    paths: tuple[PathPlan, ...]
    histories: tuple[HistoryPlan, ...]
    values_by_rank: np.ndarray  # consolidation: rank -> value (rank 0: nothing fired)
    graded: bool  # some output's value is an expression: consolidated by value, not rank
    reads_previous_intervals: bool  # level II refers to STEPS::/SITUATIONS::
    roots: tuple[ir.Node, ...]  # every constraint the levels evaluate, graded values, potentials
    fields_read: tuple[str, ...]  # the sample fields the model reads (paths included)

    @property
    def elements(self) -> tuple[ElementPlan, ...]:
        """Situations, then steps: the order of the intervals in `active` and the events."""
        return self.situations + self.steps

    @property
    def n_actions(self) -> int:
        return len(self.model.action_names)

    def corrections_by_priority(self) -> list[tuple[int, CorrectionPlan]]:
        """(solution index, correction) with the one that wins a component first: the solution
        listed first, then the correction listed first in it."""
        return [(si, c) for si, sol in enumerate(self.solutions) for c in sol.corrections]


def _is_node(value) -> bool:
    return isinstance(value, ir.Node)


def reachable(roots, properties: dict) -> list[ir.Node]:
    """Every node the roots evaluate, through the expressions of the properties they read,
    children before parents."""
    seen: set[int] = set()
    out: list[ir.Node] = []
    todo = list(roots)
    while todo:
        for node in ir.walk(todo):
            if id(node) not in seen:
                seen.add(id(node))
                out.append(node)
        todo = [
            properties[(n.observation, n.prop)]
            for n in out
            if isinstance(n, ir.Prop) and id(properties[(n.observation, n.prop)]) not in seen
        ]
    return out


def build_plan(model: Model) -> Plan:
    """The plan of a compiled model, with its state layout."""
    return _Planner(model).plan()


class _Planner:
    """Allocates the state slots of each part of a model while it plans it."""

    def __init__(self, model: Model):
        self.model = model
        self.layout = StateLayout()

    def slot(self, owner, name, attr, fill, dtype, shape=(), owned=False) -> int:
        return self.layout.add(StateKey(owner, name, attr), fill, dtype, shape, owned)

    def plan(self) -> Plan:
        m = self.model
        env = EnvSlots(
            self.slot("env", "", "seen", False, bool),
            self.slot("env", "", "episode", -1, np.int64),
            self.slot("env", "", "ep_tick", 0, np.int64),
            self.slot("env", "", "last_step", 0.0, np.float64),
            self.slot("env", "", "last_t", 0.0, np.float64),
        )
        observations = tuple(self.observation(o) for o in m.observations.values())
        situations = {name: self.interval("situation", name) for name in m.situations}
        steps = {name: self.interval("step", name) for name in m.steps}
        values = _ranked_values(m)
        solutions = tuple(
            self.solution(si, sol, situations, steps, values) for si, sol in enumerate(m.solutions)
        )
        properties = {
            (o.name, p): node for o in m.observations.values() for p, node in o.properties.items()
        }
        roots, graded = _roots(m)
        nodes = reachable(roots, properties)
        trajectories = sorted(
            {(n.observation, n.step) for n in nodes if isinstance(n, ir.Trajectory)}
        )
        histories = tuple(
            HistoryPlan(
                n, self.slot("history", f"{k}", type(n).__name__, np.nan, np.float64, None, True)
            )
            for k, n in enumerate(n for n in nodes if isinstance(n, ir.HISTORIES))
        )
        return Plan(
            model=m,
            layout=self.layout,
            env=env,
            properties=properties,
            observers={o.name: o.observer for o in m.observations.values() if o.observer},
            observations=observations,
            situations=tuple(
                ElementPlan("situation", el.name, el.start, el.general, el.end, slots, None)
                for el, slots in zip(m.situations.values(), situations.values(), strict=True)
            ),
            steps=tuple(
                ElementPlan("step", el.name, el.start, el.general, el.end, slots, gates)
                for el, slots, gates in zip(
                    m.steps.values(), steps.values(), self.gates(situations), strict=True
                )
            ),
            solutions=solutions,
            shaping=tuple(
                ShapingPlan(
                    "" if si is None else m.solutions[si].name,
                    sh.potential,
                    sh.gamma,
                    None if si is None else solutions[si].both,
                    self.slot("shaping", f"{si}", "previous", np.nan, np.float64),
                )
                for si, sh in m.potentials()
            ),
            paths=tuple(self.path(obs, step, steps[step]) for obs, step in trajectories),
            histories=histories,
            values_by_rank=np.array([0.0] + values),
            graded=bool(graded),
            reads_previous_intervals=any(isinstance(n, ir.Point) and n.previous for n in nodes),
            roots=tuple(roots),
            fields_read=tuple(
                sorted(
                    {n.name for n in nodes if isinstance(n, ir.Field)}
                    | {m.observations[obs].fuzzy_field for obs, _ in trajectories}
                )
            ),
        )

    def observation(self, o) -> ObservationPlan:
        return ObservationPlan(
            o.name,
            o.present,
            o.pending,
            self.slot("observation", o.name, "exists", False, bool),
            self.slot("observation", o.name, "pend", 0, np.int64),
            self.slot("observation", o.name, "just_new", False, bool),
        )

    def interval(self, kind: str, name: str) -> IntervalSlots:
        return IntervalSlots(
            self.slot(kind, name, "active", False, bool),
            *(
                self.slot(kind, name, attr, np.nan, np.float64)
                for attr in ("start", "end", "start_t", "end_t")
            ),
        )

    def gates(self, situations: dict) -> list[tuple[int, ...]]:
        """Per step: the active slots of the situations of its solutions."""
        m = self.model
        return [
            tuple(
                situations[sit].active
                for sit in sorted({s.situation for s in m.solutions if s.step == name})
            )
            for name in m.steps
        ]

    def solution(self, si: int, sol, situations, steps, values: list) -> SolutionPlan:
        owner = f"{si}:{sol.name}"
        rank = {v: i + 1 for i, v in enumerate(values)}
        outputs = []
        for ci, c in enumerate(sol.conditions):
            for value, satisfied, tag in (
                (c.reward, True, "reward"),
                (c.penalty, False, "penalty"),
            ):
                if value is None:
                    continue
                once = None
                if c.mode == "once":
                    once = self.slot("solution", owner, f"condition {ci}:{tag} given", False, bool)
                outputs.append(
                    OutputPlan(
                        c.name,
                        c.constraint,
                        satisfied,
                        value,
                        rank[value] if isinstance(value, float) else 0,
                        once,
                        TERMINATE_CODES[c.terminate],
                    )
                )
        corrections = tuple(
            CorrectionPlan(
                k.name,
                k.when,
                k.for_ticks,
                self.slot("solution", owner, f"correction {ki}:count", 0, np.int64),
                tuple(sorted(k.hint.items())),
                tuple(sorted(k.magnitude.items())),
            )
            for ki, k in enumerate(sol.corrections)
        )
        return SolutionPlan(
            sol.name,
            situations[sol.situation].active,
            steps[sol.step].active,
            self.slot("solution", owner, "both", False, bool),
            tuple(outputs),
            corrections,
        )

    def path(self, obs: str, step: str, interval: IntervalSlots) -> PathPlan:
        o = self.model.observations[obs]
        stats = tuple(
            (stat, self.slot("path", f"{obs}:{step}", stat, 0.0, np.float64, shape, owned=True))
            for stat, shape in T.STAT_SHAPES.items()
        )
        return PathPlan(obs, step, o.fuzzy_field, o.epsilon, interval, stats)


def _ranked_values(model: Model) -> list[float]:
    """Every number a condition can give, ranked for consolidation by |v|, a negative above
    its positive."""
    values = {
        v
        for s in model.solutions
        for c in s.conditions
        for v in (c.reward, c.penalty)
        if isinstance(v, float)
    }
    return sorted(values, key=lambda v: (abs(v), v < 0))


def _roots(model: Model) -> tuple[list[ir.Node], list[ir.Node]]:
    """(every node the levels evaluate directly, the graded values among them)."""
    roots = [o.present for o in model.observations.values() if o.present is not None]
    for el in (*model.situations.values(), *model.steps.values()):
        roots += [n for n in (el.start, el.general, el.end) if n is not None]
    graded = []
    for sol in model.solutions:
        roots += [c.constraint for c in sol.conditions] + [k.when for k in sol.corrections]
        graded += [v for c in sol.conditions for v in (c.reward, c.penalty) if _is_node(v)]
    potentials = [sh.potential for _, sh in model.potentials()]
    return roots + graded + potentials, graded
