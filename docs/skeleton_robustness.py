"""Draw docs/skeleton-robustness.png and print its table: the scripted expert's success rate,
with the supervisor's verdicts, against the skeleton tracker's faults, with the feed's robot
self-filter off and on (the same seeds).

- noise (0, 0.02, 0.05 m per axis) x dropped frames (0, 10, 30 %), no misidentification;
- misidentification, at 0.02 m noise: a misidentification starting in 0, 1, 3 or 10 % of the
  frames, each lasting 10 to 40 frames, of each kind: 4 keypoints on the robot's links
  (`misidentify`), the robot taken for a person (`phantom`), the worker and that phantom
  swapping identities (`swap`);
- and the worker's hand reaching onto the robot mid-extraction (worker.REACH_IN), which must
  end every episode on the model's safety condition, filter on or off.

Each setting runs `--episodes` drawn episodes (default 100) of the MuJoCo simulation.

    python docs/skeleton_robustness.py [--episodes 100] [--position-error 0.035] [--figure PATH]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cep_supervisor.adapters.camera_skeleton.feed import FaultConfig  # noqa: E402
from cep_supervisor.adapters.camera_skeleton.selffilter import FilterConfig  # noqa: E402
from cep_supervisor.adapters.sim.agent import run_episodes  # noqa: E402
from cep_supervisor.adapters.sim.env import HriDisassemblyVectorEnv  # noqa: E402
from cep_supervisor.adapters.sim.task import TaskConfig  # noqa: E402
from cep_supervisor.adapters.sim.worker import REACH_IN  # noqa: E402

OUT = Path(__file__).with_name("skeleton-robustness.png")
NOISE = (0.0, 0.02, 0.05)
DROP = (0.0, 0.1, 0.3)
MISIDENTIFY = (0.0, 0.01, 0.03, 0.1)
KINDS = {
    "misidentify": "4 keypoints on the links",
    "phantom": "the robot taken for a person",
    "swap": "worker and phantom swapping",
}


def success(faults: FaultConfig, self_filter, episodes: int, seed: int, scenario=None):
    """(success rate, {why not successful: episodes}, the feed's `filter_stats` or None, the
    episodes ended by the safety condition)."""
    config = TaskConfig(skeleton=faults, self_filter=self_filter)
    env = HriDisassemblyVectorEnv(16, config=config, scenario=scenario)
    summary = run_episodes(env, "expert", episodes, seed=seed)
    feed = env.task.skeleton_feed
    counters = None if feed.self_filter is None else feed.filter_stats
    env.close()
    failures: dict[str, int] = {}  # why the others were not successful
    for e in summary.episodes:
        if e.verdict != "success":
            why = " + ".join(sorted(set(e.ended_by))) or "no verdict"
            failures[why] = failures.get(why, 0) + 1
    safety = sum("Safety distance" in e.ended_by for e in summary.episodes)
    return summary.rate(), failures, counters, safety


def _why(failures: dict) -> str:
    return ", ".join(f"{v} {k}" for k, v in sorted(failures.items())) or "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--position-error",
        type=float,
        default=FilterConfig().position_error,
        help="the self-filter's position error of a keypoint (m; the default is the paper's "
        "tracker's)",
    )
    parser.add_argument("--figure", type=Path, default=OUT, help="where to draw the figure")
    args = parser.parse_args()
    n, seed = args.episodes, args.seed
    filters = {"off": None, "on": FilterConfig(position_error=args.position_error)}
    grids = {f: np.zeros((len(NOISE), len(DROP))) for f in filters}
    rows, grid_removed = [], []
    for i, noise in enumerate(NOISE):
        for j, drop in enumerate(DROP):
            faults = FaultConfig(noise=noise, drop=drop)
            got = {f: success(faults, cfg, n, seed) for f, cfg in filters.items()}
            for f in filters:
                grids[f][i, j] = got[f][0]
            rows.append((f"{noise:.2f}", f"{drop:.0%}", "off", got))
            print(rows[-1][:3], {f: g[0] for f, g in got.items()}, flush=True)
            grid_removed.append((noise, drop, got["on"][2]))
    bars = {kind: {f: [] for f in filters} for kind in KINDS}
    caught = {}  # kind: the filter's statistics over its misidentification rates
    clean: dict = {}  # and with no misidentification
    for kind in KINDS:
        for p in MISIDENTIFY:
            faults = FaultConfig(noise=0.02, **{kind: p})
            got = {f: success(faults, cfg, n, seed) for f, cfg in filters.items()}
            for f in filters:
                bars[kind][f].append(got[f][0])
            if p:
                _add(caught.setdefault(kind, {}), got["on"][2])
            else:
                _add(clean, got["on"][2])
            if p:
                rows.append(("0.02", "0%", f"{kind} {p:.0%} of frames", got))
                print(rows[-1][:3], {f: g[0] for f, g in got.items()}, flush=True)
    reach = {f: success(FaultConfig(), cfg, n, seed, REACH_IN) for f, cfg in filters.items()}

    fig = plt.figure(figsize=(14, 8.6))
    grid = fig.add_gridspec(2, 3, height_ratios=(1, 1), wspace=0.3, hspace=0.35)
    for k, f in enumerate(filters):
        ax = fig.add_subplot(grid[0, k])
        im = ax.imshow(100 * grids[f], vmin=0, vmax=100, cmap="RdYlGn", origin="lower")
        for i in range(len(NOISE)):
            for j in range(len(DROP)):
                ax.text(j, i, f"{100 * grids[f][i, j]:.0f} %", ha="center", va="center")
        ax.set_xticks(range(len(DROP)), [f"{d:.0%}" for d in DROP])
        ax.set_yticks(range(len(NOISE)), [f"{v:.2f}" for v in NOISE])
        ax.set_xlabel("dropped frames")
        if k == 0:
            ax.set_ylabel("keypoint noise (m per axis)")
        ax.set_title(f"noise x drops, self-filter {f}")
    fig.colorbar(im, ax=ax, label="expert success (%)", shrink=0.9)
    ax = fig.add_subplot(grid[0, 2])
    ax.axis("off")
    lines = ["the worker's hand onto the robot", f"(reach-in, {n} episodes):", ""]
    for f, got in reach.items():
        lines.append(f"self-filter {f}: {got[3]}/{n} end on")
        lines.append("  the safety condition")
    ax.text(0.0, 0.7, "\n".join(lines), va="top", fontsize=11)
    width = 0.38
    x = np.arange(len(MISIDENTIFY))
    for k, (kind, label) in enumerate(KINDS.items()):
        ax = fig.add_subplot(grid[1, k])
        for m, (f, colour) in enumerate(zip(filters, ("tab:gray", "tab:blue"), strict=True)):
            values = 100 * np.array(bars[kind][f])
            ax.bar(x + (m - 0.5) * width, values, width, color=colour, label=f"self-filter {f}")
            for xi, v in zip(x, values, strict=True):
                ax.text(xi + (m - 0.5) * width, v + 1, f"{v:.0f}", ha="center", fontsize=8)
        ax.set_xticks(x, [f"{p:.0%}" for p in MISIDENTIFY])
        ax.set_ylim(0, 112)
        ax.set_xlabel("frames in which a misidentification starts")
        ax.set_ylabel("expert success (%)")
        ax.set_title(f"{kind}: {label}")
        if k == 0:
            ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(
        f"Scripted expert in the MuJoCo simulation against tracker faults, robot self-filter "
        f"off and on ({n} drawn episodes per setting, supervisor's verdicts)"
    )
    fig.savefig(args.figure, dpi=100, bbox_inches="tight")
    print(args.figure)
    print(
        "| noise (m) | dropped frames | misidentification | expert success, filter off | "
        "filter on | not successful, filter off | filter on |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for noise, drop, misid, got in rows:
        off, on = got["off"], got["on"]
        print(
            f"| {noise} | {drop} | {misid} | {off[0]:.0%} | {on[0]:.0%} | {_why(off[1])} | "
            f"{_why(on[1])} |"
        )
    for f, (rate, failures, _, safety) in reach.items():
        print(
            f"reach-in, filter {f}: {safety}/{n} ended on Safety distance; success {rate:.0%}, "
            f"not successful: {_why(failures)}"
        )
    for kind in KINDS:
        for f in filters:
            print(kind, f, [f"{v:.0%}" for v in bars[kind][f]])
    print()
    print("the worker's keypoints the filter removed, filter on:")
    for noise, drop, st in grid_removed:
        print(f"  noise {noise:.2f}, drops {drop:.0%}: {st['worker_removed']} of {st['keypoints']}")
    print(
        f"  no misidentification (0.02 m, {3 * n} episodes): {clean['worker_removed']} of "
        f"{clean['keypoints']}"
    )
    print()
    rules = list(next(iter(caught.values()))["caught_by"])
    print(
        "| fault | keypoints misplaced | removed | "
        + " | ".join(f"flagged by {r}" for r in rules)
        + " | worker's keypoints removed |"
    )
    print("| --- | --- | --- | " + " | ".join("---" for _ in rules) + " | --- |")
    for kind, st in caught.items():
        m = max(st["misplaced_removed"], 1)
        share = st["misplaced_removed"] / max(st["misplaced"], 1)
        by = " | ".join(f"{st['caught_by'][r] / m:.0%}" for r in rules)
        worker = f"{st['worker_removed']} of {st['keypoints'] - st['misplaced']}"
        print(f"| {kind} | {st['misplaced']} | {share:.1%} | {by} | {worker} |")


def _add(total: dict, stats: dict) -> None:
    """Sum the feed's filter statistics into `total`."""
    for key, value in stats.items():
        if isinstance(value, dict):
            _add(total.setdefault(key, {}), value)
        else:
            total[key] = total.get(key, 0) + value


if __name__ == "__main__":
    main()
