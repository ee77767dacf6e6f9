"""Hyperparameters: the paper's (its section 5.4) and a CPU preset for a 2-core machine.

The CPU preset changes, and why:
- SAC, DDPG: batch 256 instead of 4096 (an update of 4096 samples costs about 16x more on the
  CPU, and one update per environment step is what makes off-policy agents sample-efficient);
  replay memory 100,000 instead of 15,625 (episodes are 150 to 500 ticks: the paper's memory
  holds only the last 30 to 100 episodes, and a larger one is free on this machine);
  `learning_starts` 1,000 steps of random actions before the first update.
- PPO: 8 epochs and mini-batches of 256 instead of 16 epochs and 512 (half the update time
  per rollout, the same number of gradient steps per sample within a factor of two).
Everything else (gamma 0.99, learning rate 5e-4, SAC's initial entropy coefficient 1, the
Ornstein-Uhlenbeck noise theta 0.15, sigma 0.2, base scale 0.1, PPO's 2048-step rollouts and
clip 0.2, networks of 128 and 64 units) is the paper's.

Ours in both presets, not the paper's: `action_range`, what an agent's action of +-1 means
("space": the action space's bounds; "reach": what the controller executes in one tick). PPO
uses "reach", SAC and DDPG "space"; docs/policies.md says why.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

ACTION_RANGES = ("space", "reach")
# a run's evaluation episodes (train.Run.eval_seeds); here, beside the action ranges, so that
# the command line offers both without importing PyTorch
EVAL_SEEDS = ("by-step", "fixed")


@dataclass(frozen=True)
class SACConfig:
    action_range: str = "space"  # or "reach" (above)
    buffer: int = 15_625
    batch: int = 4096
    gamma: float = 0.99
    lr: float = 5e-4
    tau: float = 0.005
    initial_alpha: float = 1.0  # the initial entropy coefficient
    learning_starts: int = 1000
    updates_per_step: float = 1.0  # gradient updates per environment step
    hint_weight: float = 1.0  # the hint-gradient term's weight
    hint_scale: float = 0.5  # e in a + h * e, in [-1, 1] action units
    imitation_weight: float = 1.0  # the imitation term's (corrective-imitation, intervention)
    hold: int = 10  # ticks an intervention holds a correction (the reference model's `for`)


@dataclass(frozen=True)
class DDPGConfig:
    action_range: str = "space"  # or "reach" (above)
    buffer: int = 15_625
    batch: int = 4096
    gamma: float = 0.99
    lr: float = 5e-4
    tau: float = 0.005
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    noise_scale: float = 0.1
    learning_starts: int = 1000
    updates_per_step: float = 1.0
    hint_weight: float = 1.0
    hint_scale: float = 0.5
    imitation_weight: float = 1.0
    hold: int = 10


@dataclass(frozen=True)
class PPOConfig:
    action_range: str = "reach"  # or "space" (above)
    rollout: int = 2048  # environment steps per update, all environments together
    epochs: int = 16
    minibatch: int = 512
    clip: float = 0.2
    gamma: float = 0.99
    gae_lambda: float = 0.95
    lr: float = 5e-4
    entropy: float = 0.0
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    hint_weight: float = 1.0
    hint_scale: float = 0.5
    imitation_weight: float = 1.0
    hold: int = 10


PAPER = {"sac": SACConfig(), "ddpg": DDPGConfig(), "ppo": PPOConfig()}
CPU = {
    "sac": replace(SACConfig(), batch=256, buffer=100_000),
    "ddpg": replace(DDPGConfig(), batch=256, buffer=100_000),
    "ppo": replace(PPOConfig(), epochs=8, minibatch=256),
}
PRESETS = {"paper": PAPER, "cpu": CPU}
