"""Draw docs/skeleton-robustness.png and print its table: the scripted expert's success rate,
with the supervisor's verdicts, against the skeleton tracker's faults.

- noise (0, 0.02, 0.05 m per axis) x dropped frames (0, 10, 30 %), no misidentification;
- misidentification (a misidentification starting in 0, 1, 3 or 10 % of the frames, each
  lasting 10 to 40 frames with 4 keypoints on the robot's links), at 0.02 m noise.

Each setting runs `--episodes` drawn episodes (default 100) of the MuJoCo simulation.

    python docs/skeleton_robustness.py [--episodes 100]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cep_supervisor.adapters.camera_skeleton.feed import FaultConfig  # noqa: E402
from cep_supervisor.adapters.sim.agent import run_episodes  # noqa: E402
from cep_supervisor.adapters.sim.env import HriDisassemblyVectorEnv  # noqa: E402
from cep_supervisor.adapters.sim.task import TaskConfig  # noqa: E402

OUT = Path(__file__).with_name("skeleton-robustness.png")
NOISE = (0.0, 0.02, 0.05)
DROP = (0.0, 0.1, 0.3)
MISIDENTIFY = (0.0, 0.01, 0.03, 0.1)


def success(faults: FaultConfig, episodes: int, seed: int) -> tuple[float, dict]:
    env = HriDisassemblyVectorEnv(16, config=TaskConfig(skeleton=faults))
    summary = run_episodes(env, "expert", episodes, seed=seed)
    env.close()
    failures: dict[str, int] = {}  # why the others were not successful
    for e in summary.episodes:
        if e.verdict != "success":
            why = " + ".join(sorted(set(e.ended_by))) or "no verdict"
            failures[why] = failures.get(why, 0) + 1
    return summary.rate(), failures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    grid = np.zeros((len(NOISE), len(DROP)))
    rows = []
    for i, noise in enumerate(NOISE):
        for j, drop in enumerate(DROP):
            rate, failures = success(FaultConfig(noise=noise, drop=drop), args.episodes, args.seed)
            grid[i, j] = rate
            rows.append((f"{noise:.2f}", f"{drop:.0%}", "off", rate, failures))
    mis = []
    for p in MISIDENTIFY:
        rate, failures = success(FaultConfig(noise=0.02, misidentify=p), args.episodes, args.seed)
        mis.append(rate)
        if p:
            rows.append(("0.02", "0%", f"{p:.0%} of frames", rate, failures))

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2), width_ratios=(1, 1.2))
    im = ax1.imshow(100 * grid, vmin=0, vmax=100, cmap="RdYlGn", origin="lower")
    for i in range(len(NOISE)):
        for j in range(len(DROP)):
            ax1.text(j, i, f"{100 * grid[i, j]:.0f} %", ha="center", va="center")
    ax1.set_xticks(range(len(DROP)), [f"{d:.0%}" for d in DROP])
    ax1.set_yticks(range(len(NOISE)), [f"{n:.2f}" for n in NOISE])
    ax1.set_xlabel("dropped frames")
    ax1.set_ylabel("keypoint noise (m per axis)")
    ax1.set_title("noise x dropped frames")
    fig.colorbar(im, ax=ax1, label="expert success (%)")
    ax2.bar([f"{p:.0%}" for p in MISIDENTIFY], [100 * r for r in mis], color="tab:blue")
    for k, r in enumerate(mis):
        ax2.text(k, 100 * r + 1, f"{100 * r:.0f} %", ha="center")
    ax2.set_ylim(0, 110)
    ax2.set_xlabel("frames in which a misidentification starts (0.02 m noise)")
    ax2.set_ylabel("expert success (%)")
    ax2.set_title("keypoints snapping onto the robot's links")
    fig.suptitle(
        f"Scripted expert in the MuJoCo simulation against tracker faults "
        f"({args.episodes} drawn episodes per setting, supervisor's verdicts)"
    )
    fig.tight_layout()
    fig.savefig(OUT, dpi=110)
    print(OUT)
    print("| noise (m) | dropped frames | misidentification | expert success | not successful |")
    print("| --- | --- | --- | --- | --- |")
    for noise, drop, misid, rate, failures in rows:
        why = ", ".join(f"{v} {k}" for k, v in sorted(failures.items())) or "-"
        print(f"| {noise} | {drop} | {misid} | {rate:.0%} | {why} |")


if __name__ == "__main__":
    main()
