"""The paper's experiment (section 5.4, Fig. 6, Table 2) on our simulation: every agent x every
feedback mode x several seeds, learning curves as mean and standard deviation, the step at
which each curve stabilised, and repeated evaluations of the best checkpoint.

"Stabilised": the mean evaluation-success curve (over seeds) is smoothed with a moving
average of 3 evaluations; its final value is the mean of the last 3 smoothed points; the
curve stabilised at the first evaluation step from which the smoothed curve stays within 5
points of that final value.

Runs that already have a learning curve in --out are not trained again, so an interrupted
experiment goes on where it stopped.

    python bench/reproduce.py                 # 3 agents x 4 modes x 5 seeds x 60k steps
    python bench/reproduce.py --quick         # a smoke test: minutes
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from cep_supervisor.adapters.sim.env import HriDisassemblyVectorEnv  # noqa: E402
from cep_supervisor.policies.modes import MODES  # noqa: E402
from cep_supervisor.policies.train import Run, Scale, evaluate, load, train  # noqa: E402

AGENTS = ("sac", "ddpg", "ppo")
WINDOW, BAND = 3, 0.05


def curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = list(csv.DictReader(open(path)))
    return np.array([int(r["step"]) for r in rows]), np.array(
        [float(r["eval_success"]) for r in rows]
    )


def stabilised(steps: np.ndarray, mean: np.ndarray) -> int | None:
    """The first step from which the smoothed mean stays within BAND of its final value."""
    if len(mean) < WINDOW:
        return None
    smooth = np.convolve(mean, np.ones(WINDOW) / WINDOW, mode="valid")
    final = smooth[-WINDOW:].mean()
    inside = np.abs(smooth - final) <= BAND
    for i in range(len(smooth)):
        if inside[i:].all():
            return int(steps[i + WINDOW - 1])
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS)
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--final-evals", type=int, default=10, help="evaluations of the best")
    parser.add_argument("--out", type=Path, default=Path("runs/reproduce"))
    parser.add_argument("--quick", action="store_true", help="a smoke test of the whole path")
    args = parser.parse_args()
    if args.quick:
        args.agents, args.modes, args.seeds = ["sac", "ppo"], ["evaluative", "corrective"], 2
        args.steps, args.eval_every, args.eval_episodes, args.final_evals = 2048, 1024, 2, 2
        args.envs = 2
    console = Console()
    results = {}
    for agent in args.agents:
        for mode in args.modes:
            runs = []
            for seed in range(args.seeds):
                out = args.out / f"{agent}-{mode}-{seed}"
                if not (out / "learning_curve.csv").exists():
                    console.print(f"training {agent} {mode} seed {seed}")
                    run = Run(agent=agent, feedback=mode, steps=args.steps, seed=seed,
                              envs=args.envs, out=str(out), eval_every=args.eval_every,
                              eval_episodes=args.eval_episodes)  # fmt: skip
                    train(run)
                runs.append(out)
            results[(agent, mode)] = runs
    table = Table(title="agent x feedback mode: evaluation success (the policy alone)")
    for col in ("agent", "mode", "seeds", "final (mean ± sd)", "stabilised at",
                "best checkpoint, evaluated", "best seed"):  # fmt: skip
        table.add_column(col)
    summary = []
    fig, axes = plt.subplots(1, len(args.agents), figsize=(5 * len(args.agents), 4), squeeze=False)
    space = HriDisassemblyVectorEnv(1).single_action_space
    scale = Scale(space.low.astype(np.float64), space.high.astype(np.float64))
    for (agent, mode), runs in results.items():
        curves = [curve(r / "learning_curve.csv") for r in runs]
        n = min(len(c[0]) for c in curves)
        steps = curves[0][0][:n]
        values = np.array([c[1][:n] for c in curves])
        mean, sd = values.mean(axis=0), values.std(axis=0)
        at = stabilised(steps, mean)
        ax = axes[0, args.agents.index(agent)]
        ax.plot(steps, 100 * mean, label=mode)
        ax.fill_between(steps, 100 * (mean - sd), 100 * (mean + sd), alpha=0.2)
        best_seed = int(np.argmax([c[1].max() for c in curves]))
        model, _ = load(runs[best_seed] / "best.pt")
        finals = [
            evaluate(model, scale, args.eval_episodes, seed=50_000 + k,
                     envs=min(8, args.eval_episodes))[0]
            for k in range(args.final_evals)
        ]  # fmt: skip
        row = {
            "agent": agent,
            "mode": mode,
            "seeds": len(runs),
            "final_mean": float(mean[-1]),
            "final_sd": float(sd[-1]),
            "stabilised": at,
            "best_eval_mean": float(np.mean(finals)),
            "best_eval_sd": float(np.std(finals)),
            "best_seed": best_seed,
        }
        summary.append(row)
        table.add_row(
            agent, mode, str(len(runs)), f"{mean[-1]:.1%} ± {sd[-1]:.1%}",
            "-" if at is None else f"{at:,}", f"{np.mean(finals):.1%} ± {np.std(finals):.1%}",
            str(best_seed),
        )  # fmt: skip
    for k, agent in enumerate(args.agents):
        ax = axes[0, k]
        ax.set_title(agent.upper())
        ax.set_xlabel("environment steps")
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0, 0].set_ylabel("evaluation success (%), mean ± sd over seeds")
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "curves.png", dpi=110)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    console.print(table)
    console.print(f"curves: {args.out / 'curves.png'}, summary: {args.out / 'summary.json'}")


if __name__ == "__main__":
    main()
