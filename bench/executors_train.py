"""Training does not depend on the executor: one seed of each agent (SAC, DDPG, PPO) trained on
the HRI simulation with the numpy and with the compiled executor, and the supervisor's answers
of every training tick compared (reward, termination, hint, correction, per environment).

Identical answers from identical seeds make identical runs; where they part, the first tick
that differs is named with what differed, so that it can be explained.

    python bench/executors_train.py [--steps 5000] [--agents sac ddpg ppo] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from cep_supervisor import load_model
from cep_supervisor.adapters.sim import supervision
from cep_supervisor.policies.train import Run, train


class Recording(supervision.InProcessSupervisor):
    """The in-process supervisor, keeping every answer it gives."""

    log: list = []

    def judge(self, task, rows, reset):
        fb = super().judge(task, rows, reset)
        self.log.append(
            np.concatenate(
                [fb.reward[:, None], fb.terminate[:, None], fb.hint, fb.correction], axis=1
            ).copy()
        )
        return fb


def answers(agent: str, backend: str, steps: int, seed: int) -> list[np.ndarray]:
    torch.set_num_threads(1)
    Recording.log = []
    with tempfile.TemporaryDirectory() as out:
        run = Run(agent=agent, feedback="corrective", steps=steps, seed=seed, envs=4,
                  out=out, eval_every=10 * steps, eval_episodes=1)  # fmt: skip
        supervisor = Recording(load_model("hri_disassembly"), 4, backend=backend)
        train(run, supervisor=supervisor, eval_at_end=False)
    return Recording.log


def first_difference(a: list, b: list):
    for k, (x, y) in enumerate(zip(a, b, strict=False)):
        if x.shape != y.shape or not np.array_equal(x, y):
            return k, x, y
    if len(a) != len(b):
        return min(len(a), len(b)), None, None
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--agents", nargs="+", default=["sac", "ddpg", "ppo"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = []
    for agent in args.agents:
        numpy_log = answers(agent, "numpy", args.steps, args.seed)
        compiled_log = answers(agent, "compiled", args.steps, args.seed)
        diff = first_difference(numpy_log, compiled_log)
        row = {"agent": agent, "ticks": len(numpy_log), "identical": diff is None}
        if diff is not None:
            k, x, y = diff
            row["first_difference"] = {
                "tick": k,
                "numpy": None if x is None else x.tolist(),
                "compiled": None if y is None else y.tolist(),
            }
        rows.append(row)
    if args.json:
        print(json.dumps({"rows": rows}, indent=1))
        return
    table = Table(title=f"{args.steps} training steps, seed {args.seed}: numpy vs compiled")
    for col in ("agent", "ticks judged", "answers", "first difference"):
        table.add_column(col)
    for row in rows:
        first = row.get("first_difference")
        table.add_row(
            row["agent"],
            str(row["ticks"]),
            "identical" if row["identical"] else "differ",
            "-" if first is None else f"tick {first['tick']}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
