"""Draw the learning curve of one or more training runs (their learning_curve.csv) as a PNG:
evaluation success (the deterministic policy alone) and training success against steps.

    python docs/learning_curve.py runs/sac-corrective-1/learning_curve.csv [...] \
        [--out docs/learning-curve-sac-corrective.png]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("curves", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("docs/learning-curve.png"))
    parser.add_argument("--title", default="SAC with corrective feedback on the HRI simulation")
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
    ax.set_title(args.title)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(args.out)


if __name__ == "__main__":
    main()
