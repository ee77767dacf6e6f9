"""Training throughput: environment steps per second, updates included, of our SAC against
Stable-Baselines3's SAC on the same HRI environment and settings, in the same run.

Settings, both: one environment with the in-process supervisor, networks of 128 and 64 units,
batch 256, one gradient update per step after 1,000 random steps, replay memory 100,000,
learning rate 5e-4, gamma 0.99, initial entropy coefficient 1, evaluative feedback (SB3 has no
corrective mode), no evaluation. Each timed run is `--steps` steps from scratch; the runs of
the two alternate and the median is reported. Target: ours at least as fast.

    pip install stable-baselines3   # not a dependency of the project
    python bench/train.py [--steps 4000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from cep_supervisor.adapters.sim.env import HriDisassemblyEnv
from cep_supervisor.policies.train import Run, train


def ours(steps: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        run = Run(agent="sac", feedback="evaluative", steps=steps, envs=1, out=out,
                  eval_every=10**9, eval_episodes=1)  # fmt: skip
        t0 = time.perf_counter()
        train(run, eval_at_end=False)
        return steps / (time.perf_counter() - t0)


def stable_baselines(steps: int) -> float:
    from stable_baselines3 import SAC

    model = SAC(
        "MlpPolicy",
        HriDisassemblyEnv(),
        policy_kwargs={"net_arch": [128, 64]},
        learning_rate=5e-4,
        buffer_size=100_000,
        learning_starts=1000,
        batch_size=256,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto_1.0",
        device="cpu",
        verbose=0,
        seed=0,
    )
    t0 = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    results = {"cep-supervisor SAC": [], "Stable-Baselines3 SAC": []}
    for _ in range(args.repeats):
        results["cep-supervisor SAC"].append(ours(args.steps))
        results["Stable-Baselines3 SAC"].append(stable_baselines(args.steps))
    table = Table(title=f"SAC training throughput, {args.steps} steps per run, torch threads "
                        f"{torch.get_num_threads()}")  # fmt: skip
    for col in ("agent", "median steps/s", "runs", "vs SB3"):
        table.add_column(col, justify="left" if col == "agent" else "right")
    sb3 = float(np.median(results["Stable-Baselines3 SAC"]))
    for name, runs in results.items():
        med = float(np.median(runs))
        table.add_row(
            name, f"{med:,.0f}", ", ".join(f"{r:,.0f}" for r in runs), f"{med / sb3:.2f}x"
        )
    Console().print(table)
    ratio = float(np.median(results["cep-supervisor SAC"])) / sb3
    print(f"target: ours at least as fast as SB3's: {'met' if ratio >= 1 else 'NOT met'}")


if __name__ == "__main__":
    main()
