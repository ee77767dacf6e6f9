"""A training run's options (`cep-supervisor train`), apart from the training loop so that the
command line builds its parser without importing PyTorch (the core install has none)."""

from __future__ import annotations

from dataclasses import dataclass, field

from cep_supervisor.service.options import at_least_one, backend_option, option

from .modes import MODES
from .presets import ACTION_RANGES, EVAL_SEEDS


@dataclass
class Run:
    """A training run (`cep-supervisor train`: the options declared here)."""

    agent: str = option("sac", "the agent", choices=["sac", "ddpg", "ppo"])
    feedback: str = option(
        "corrective", "what the agent learns from the supervisor (docs/policies.md)", choices=MODES
    )
    steps: int = option(50_000, "environment steps", type=int)
    seed: int = option(0, "seed of the episodes' draws", type=int)
    envs: int = option(4, "environments stepped together", type=at_least_one)
    preset: str = option(
        "cpu", "the hyperparameters: the paper's, or smaller ones that train on a CPU",
        choices=["cpu", "paper"],
    )  # fmt: skip
    out: str = "runs/sac-corrective"
    eval_every: int = option(5_000, "steps between evaluations", type=int)
    eval_episodes: int = option(40, "episodes per evaluation", type=int)
    # "space" or "reach"; None: the preset's (presets.py)
    action_range: str | None = option(
        None, "what the agent's +-1 means: the action space's bounds or the controller's reach "
        "in one tick (default: the preset's; docs/policies.md)", choices=ACTION_RANGES,
    )  # fmt: skip
    overrides: dict = field(default_factory=dict)  # hyperparameter: value, over the preset's
    # the evaluations' episodes: "by-step" (seeds from 10,000 + step: other episodes at every
    # evaluation) or "fixed" (the same episodes every time, seeds from 10,000: the curve then
    # moves only where the policy does)
    eval_seeds: str = option(
        "by-step", "the evaluations' episodes: others at every evaluation (by-step, seeds from "
        "10,000 + step) or the same ones every time (fixed)", choices=EVAL_SEEDS,
    )  # fmt: skip
    # also play each evaluation's episodes with the corrections executed: how far the policy
    # alone is from the behaviour the supervisor makes of it
    eval_corrected: bool = False
    # a user's own task: a Gymnasium id (None: the HRI simulation), the model that judges it
    # (None: hri_disassembly), where its samples' fields come from (None: info["fields"]), and
    # what the agent is rewarded with ("supervisor", or "env": the environment's own reward)
    env: str | None = None
    model: str | None = None
    fields: str | None = None
    reward: str = "supervisor"
    # set by `train`, not a choice: the working directory the run's own modules (the env id's
    # `module:`, a module-form fields function) were imported from, so that `eval` finds them
    # again from any directory (usercode.py)
    workdir: str | None = None
    backend: str | None = backend_option()  # the in-process engine's executor
