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
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

MODES = ("evaluative", "corrective", "hint-gradient", "decay", "corrective-imitation")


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

    def __init__(self, mode: str, low, high, rng: np.random.Generator, decay=None):
        if mode not in MODES:
            raise ValueError(f"unknown feedback mode {mode!r}; one of {', '.join(MODES)}")
        self.mode = mode
        self.low, self.high = np.asarray(low), np.asarray(high)
        self.rng = rng
        self.decay = decay or DecaySchedule()
        self.uses_hints = mode == "hint-gradient"
        self.imitates = mode == "corrective-imitation"  # the executed corrections

    def executed(self, action: np.ndarray, correction: np.ndarray, corrects: np.ndarray):
        """(the action to execute, the mask of the components replaced)."""
        replace = corrects.astype(bool)
        if self.mode in ("evaluative", "hint-gradient"):
            replace = np.zeros_like(replace)
        elif self.mode == "decay":
            replace = replace & (self.rng.random(replace.shape[0]) < self.decay.p)[:, None]
        out = np.where(replace, correction, action)
        return np.clip(out, self.low, self.high), replace

    def episodes_ended(self, successes) -> None:
        self.decay.record(successes)
