"""What the reference model's corrections can do on the HRI simulation by themselves: the
success of fixed policies with the corrections not executed, executed as given (the paper's
corrective feedback), and each held for some ticks once given (the `intervention` mode); and,
for a trained checkpoint, where its executed corrections fall (which solution) and whether
they point towards the cube. docs/results.md ("The diagnosis") quotes both.

    python bench/corrections.py                          # the fixed policies, a table
    python bench/corrections.py --checkpoint RUN/last.pt # where a policy's corrections fall
    python bench/corrections.py --json
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import numpy as np
from rich.console import Console
from rich.table import Table

from cep_supervisor.adapters.sim.env import Supervised

HOLDS = (0, 1, 5, 10, 20)  # 0: not executed; 1: executed as given; k: held for k ticks


def policies(rng: np.random.Generator) -> dict:
    return {
        "does nothing": lambda core: np.zeros((core.n, 2)),
        "random": lambda core: rng.uniform(core.low, core.high, (core.n, 2)),
    }


def play(policy, hold: int, episodes: int, n: int = 8, seed: int = 5) -> dict:
    """Success of `policy` over `episodes` episodes, corrections held for `hold` ticks once
    given (0: none executed), and the share of ticks with a correction executed."""
    core = Supervised(n)
    rng = np.random.default_rng(seed)
    core.reset(np.arange(n), rng)
    left, held = np.zeros((n, 2), dtype=np.int64), np.zeros((n, 2))
    outcomes, corrected, ticks = Counter(), 0, 0
    while sum(outcomes.values()) < episodes:
        action = policy(core)
        if hold:
            left[core.corrected] = hold
            held[core.corrected] = core.correction[core.corrected]
            action = np.where(left > 0, held, action)
            corrected += int((left > 0).any(axis=1).sum())
            left = np.maximum(left - 1, 0)
        ticks += n
        _, _, fb = core.step(action)
        ended = fb.terminate != 0
        done = np.flatnonzero(ended | core.truncated(ended))
        for i in done:
            outcomes[("truncated", "success", "failure")[int(fb.terminate[i])]] += 1
        if len(done):
            core.reset(done, rng)
            left[done] = 0
    return {
        "success": outcomes["success"] / sum(outcomes.values()),
        "corrected_share": corrected / ticks,
    }


def where(checkpoint: str, episodes: int, n: int = 8, seed: int = 7) -> dict:
    """Where the executed corrections of a checkpoint's deterministic policy fall, by
    solution, and, in Place, whether each corrected component points towards the cube."""
    import torch

    from cep_supervisor.policies.train import load

    torch.set_num_threads(1)
    agent, _, scale = load(checkpoint)
    core = Supervised(n, corrective=True)
    rng = np.random.default_rng(seed)
    core.reset(np.arange(n), rng)
    solutions, towards, ended = Counter(), Counter(), 0
    while ended < episodes:
        obs = core.task.observation()
        correction = core.correction.copy()
        _, replaced, fb = core.step(scale.to_env(agent.act(obs, deterministic=True)))
        for i in np.flatnonzero(replaced.any(axis=1)):
            active = fb.active(i)
            solution = "/".join(active["situations"][:1] + active["steps"][:1])
            solutions[solution] += 1
            if "Place" in solution:
                cube = core.task.worker.target[i] - core.task.physics.tcp[i, :2]
                for c in np.flatnonzero(replaced[i]):
                    good = np.sign(correction[i, c]) == np.sign(cube[c])
                    towards[(solution, "towards the cube" if good else "away from it")] += 1
        done = np.flatnonzero((fb.terminate != 0) | core.truncated(fb.terminate != 0))
        if len(done):
            ended += len(done)
            core.reset(done, rng)
    total = sum(solutions.values()) or 1
    return {
        "corrected_ticks": sum(solutions.values()),
        "by_solution": {k: round(v / total, 3) for k, v in solutions.most_common()},
        "place_components": {f"{k[0]}: {k[1]}": v for k, v in towards.most_common()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--checkpoint", help="where this policy's executed corrections fall")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    console = Console()
    if args.checkpoint:
        result = where(args.checkpoint, args.episodes)
        if args.json:
            print(json.dumps(result, indent=1))
            return
        console.print(result)
        return
    # each cell draws its random actions from a generator of its own, seeded alike
    rows = {
        name: {
            hold: play(policies(np.random.default_rng(0))[name], hold, args.episodes)
            for hold in HOLDS
        }
        for name in policies(np.random.default_rng(0))
    }
    if args.json:
        print(
            json.dumps(
                {name: {str(h): r for h, r in row.items()} for name, row in rows.items()}, indent=1
            )
        )
        return
    table = Table(title=f"success over {args.episodes} episodes (share of ticks corrected)")
    table.add_column("policy")
    for hold in HOLDS:
        table.add_column({0: "not executed", 1: "executed as given"}.get(hold, f"held {hold}"))
    for name, row in rows.items():
        table.add_row(
            name, *(f"{r['success']:.0%} ({r['corrected_share']:.0%})" for r in row.values())
        )
    console.print(table)


if __name__ == "__main__":
    main()
