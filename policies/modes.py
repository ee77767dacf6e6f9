"""The ways an agent takes the supervisor's feedback (docs/policies.md), applied in the training
loop where a reader sees them.

- `evaluative`: the supervisor's reward only; the agent's own action is executed and stored.
- `corrective`: the reward, and the supervisor's corrections executed (docs/language.md,
  Corrections): each corrected component of the agent's action is replaced; the agents store
  the executed action (paper 5.3), and PPO takes its ratio over the components the agent chose
  (ppo.py).
- `hint-gradient`: the reward, and no executed corrections: the hints (-1/0/+1 per component)
  add a D-COACH-style term to the actor's loss that moves the policy's mean action towards
  `a + h * e` on hinted samples (the paper's future work: directional cues, not values).
- `decay`: corrective, but each correction is executed only with probability
  p = max(p_min, 1 - s), s the success rate of the agent's last `window` training episodes:
  the supervisor corrects less as the agent learns (the paper's other future work).
- `corrective-imitation`: corrective, and the actor also imitates the corrections it was
  given: a behaviour-cloning term moves the policy's mean action towards the executed
  correction on the components it replaced. Ours, not the paper's: with corrections executed a
  wrong action costs the agent little (the supervisor rescues the episode), so the critic alone
  does not teach the actor what the correction knew.
- `intervention`: corrective-imitation, with each correction held: once the supervisor
  corrects a component, the correction is executed on it for the next `hold` ticks (the
  supervisor takes the component over, as a person intervening would), and the actor imitates
  every tick of it. Ours: a correction that is executed puts the trend right at once, so the
  supervisor stops correcting the next tick, and a trend rule with a consistency threshold
  (the reference model's `for = 10`) gives one corrected tick in 10 to 20, too few to change
  an episode (docs/results.md, the diagnosis).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

MODES = (
    "evaluative",
    "corrective",
    "hint-gradient",
    "decay",
    "corrective-imitation",
    "intervention",
)


@dataclass
class DecaySchedule:
    window: int = 20  # episodes
    p_min: float = 0.1

    def __post_init__(self):
        self._outcomes: deque = deque(maxlen=self.window)

    def record(self, successes) -> None:
        self._outcomes.extend(bool(s) for s in successes)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self._outcomes)) if self._outcomes else 0.0

    @property
    def p(self) -> float:
        """The probability that a correction is executed now."""
        return max(self.p_min, 1.0 - self.success_rate)


class Feedback:
    """One mode: which corrections to execute, and whether hints enter the actor's loss."""

    def __init__(self, mode: str, low, high, rng: np.random.Generator, decay=None,
                 hold: int = 10):  # fmt: skip
        """hold: for `intervention`, the ticks a correction is executed for once given."""
        if mode not in MODES:
            raise ValueError(f"unknown feedback mode {mode!r}; one of {', '.join(MODES)}")
        if hold < 1:
            raise ValueError(f"hold={hold}: a correction is held for at least 1 tick")
        self.mode = mode
        self.low, self.high = np.asarray(low), np.asarray(high)
        self.rng = rng
        self.decay = decay or DecaySchedule()
        self.uses_hints = mode == "hint-gradient"
        # the executed corrections
        self.imitates = mode in ("corrective-imitation", "intervention")
        self.hold = hold
        self._left: np.ndarray | None = None  # per environment and component: ticks held yet
        self._held: np.ndarray | None = None  # the correction held

    def executed(self, action: np.ndarray, correction: np.ndarray, corrects: np.ndarray):
        """(the action to execute, the mask of the components replaced)."""
        replace = corrects.astype(bool)
        if self.mode in ("evaluative", "hint-gradient"):
            replace = np.zeros_like(replace)
        elif self.mode == "decay":
            replace = replace & (self.rng.random(replace.shape[0]) < self.decay.p)[:, None]
        elif self.mode == "intervention":
            if self._left is None:
                self._left = np.zeros(replace.shape, dtype=np.int64)
                self._held = np.zeros(replace.shape)
            self._left[replace] = self.hold  # a new correction starts (or renews) a hold
            self._held[replace] = correction[replace]
            replace, correction = self._left > 0, self._held
            self._left = np.maximum(self._left - 1, 0)
        out = np.where(replace, correction, action)
        return np.clip(out, self.low, self.high), replace

    def episodes_ended(self, successes, rows=None) -> None:
        """The episodes of `rows` ended (their successes): a new episode holds nothing."""
        self.decay.record(successes)
        if self._left is not None and rows is not None:
            self._left[rows] = 0
