"""A compiled model: what the model file says, checked and typed (docs/language.md).

`loader.py` makes one from a TOML file; the engine plans its evaluation from it. Expressions
are IR nodes (`ir.py`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from . import ir


@dataclass
class Observation:
    name: str
    properties: dict[str, ir.Node]
    present: ir.Node | None = None
    pending: int = 0
    fuzzy_field: str | None = None  # FUZZY:: observations: the field whose trajectory is kept
    observer: object | None = None  # a registered Python observer, called with the fields
    epsilon: float = 0.005  # FUZZY: a shorter movement leaves trajectory constraints unknown


@dataclass
class Element:
    """A step or a situation: an interval defined by start/general/end constraints."""

    kind: str  # "step" | "situation"
    name: str
    start: ir.Node | None
    general: ir.Node | None
    end: ir.Node | None


@dataclass
class Condition:
    """Its reward is given where its constraint holds, its penalty where it does not: each a
    number, or (graded feedback) an expression over the instances' properties, an IR node
    evaluated on the ticks it fires."""

    name: str
    constraint: ir.Node
    reward: float | ir.Node | None
    penalty: float | ir.Node | None
    mode: str = "every"
    terminate: str | None = None


@dataclass
class Correction:
    name: str
    when: ir.Node
    for_ticks: int
    hint: dict[int, int]  # action component index -> -1 / +1
    magnitude: dict[int, float]


@dataclass
class Shaping:
    """A potential `Phi` over instances' properties and the discount `gamma` it assumes: the
    reward gains `gamma * Phi(now) - Phi(previous tick)` (potential-based shaping, which
    leaves the optimal policy unchanged; docs/language.md, "Shaping")."""

    potential: ir.Node
    gamma: float


@dataclass
class Solution:
    situation: str
    step: str
    conditions: list[Condition]
    corrections: list[Correction]
    shaping: Shaping | None = None  # counts only while the solution is active

    @property
    def name(self) -> str:
        return f"{self.situation}/{self.step}"


@dataclass
class Model:
    """A compiled model: what the engine evaluates."""

    name: str
    dt: float
    action_names: list[str]
    action_low: list[float]
    action_high: list[float]
    fields: dict[str, tuple] | None
    observations: dict[str, Observation]
    steps: dict[str, Element]
    situations: dict[str, Element]
    solutions: list[Solution]
    source: str = "<string>"
    sha256: str = ""
    text: str = ""  # the model file, as compiled (recordings carry it)
    view: str | None = None  # the timeline's view of the task's world (docs/timeline.md)
    shaping: Shaping | None = None  # the model's own potential, counted on every tick
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, int]:
        return {
            "observations": len(self.observations),
            "steps": len(self.steps),
            "situations": len(self.situations),
            "solutions": len(self.solutions),
            "conditions": sum(len(s.conditions) for s in self.solutions),
            "corrections": sum(len(s.corrections) for s in self.solutions),
        }

    def potentials(self) -> list[tuple[int | None, Shaping]]:
        """(solution index, or None for the model's own, its shaping) of every potential."""
        out = [(None, self.shaping)] if self.shaping is not None else []
        return out + [(k, s.shaping) for k, s in enumerate(self.solutions) if s.shaping]
