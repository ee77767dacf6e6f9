"""Draw the learning curve of one or more training runs (their learning_curve.csv) as a PNG:
evaluation success (the deterministic policy alone) and training success against steps.

    python docs/learning_curve.py runs/sac-corrective-1/learning_curve.csv [...] \
        [--out curve.png]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def describe(curve: Path) -> str:
    """What a run was: its agent, feedback mode and task, from the run.json the training
    writes beside its curve (or its folder's name, agent-mode-seed)."""
    meta = curve.parent / "run.json"
    if meta.exists():
        run = json.loads(meta.read_text())
        task = run.get("env") or "the HRI simulation"
        return f"{run['agent'].upper()}, {run['feedback']} feedback, on {task}"
    agent, _, rest = curve.parent.name.partition("-")
    mode = rest.rsplit("-", 1)[0] if rest else "?"
    return f"{agent.upper()}, {mode} feedback"


def title(curves: list[Path]) -> str:
    runs = sorted({describe(c) for c in curves})
    return runs[0] if len(runs) == 1 else "; ".join(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("curves", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("docs/learning-curve.png"))
    parser.add_argument("--title", help="default: what the runs were (agent, mode, task)")
    args = parser.parse_args()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for path in args.curves:
        rows = list(csv.DictReader(open(path)))
        steps = [int(r["step"]) for r in rows]
        label = path.stem
        ax.plot(steps, [100 * float(r["eval_success"]) for r in rows], marker="o",
                label=f"{label}: evaluation (policy alone)")  # fmt: skip
        ax.plot(steps, [100 * float(r["train_success"]) for r in rows], ls="--",
                label=f"{label}: training (last 50 episodes)")  # fmt: skip
    ax.axhline(90, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success (%), the supervisor's verdicts")
    ax.set_ylim(0, 102)
    ax.set_title(args.title or title(args.curves))
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(args.out)


if __name__ == "__main__":
    main()
