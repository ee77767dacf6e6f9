"""Simulation throughput: env steps per second of the HRI environment, one environment and a
vectorised batch of 8, physics alone and with the in-process supervisor.

Rows, all in one run, each driven by the scripted expert over whole episodes with their resets
(only the stepping and resetting is timed, not the expert):
- mujoco: two bare `mj_step` calls per tick on the same scene, the floor under everything;
- task: the simulation without a supervisor (physics, worker, skeleton feed with its robot
  self-filter, observation); task-unfiltered: the same without the self-filter, beside it;
- env: the Gymnasium environment with the in-process supervisor, on each executor (compiled,
  numpy); env-unfiltered: compiled, without the self-filter.

Targets (docs/performance.md): with the compiled executor, at least 5,000 steps/s for one
environment with the supervisor and 20,000 env-steps/s for 8.
Each row is timed in several short runs, interleaved with the others, and its median run is
reported, so a slow phase of the machine hits every row alike.

    python bench/sim.py [--steps 4000] [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import time
from functools import partial

import mujoco
import numpy as np
from rich.console import Console
from rich.table import Table

from cep_supervisor.adapters.sim.controllers import ScriptedExpert
from cep_supervisor.adapters.sim.env import HriDisassemblyEnv, HriDisassemblyVectorEnv
from cep_supervisor.adapters.sim.scene import build_model
from cep_supervisor.adapters.sim.task import HriTask, TaskConfig


def run_mujoco(n: int, steps: int) -> float:
    models = [build_model() for _ in range(n)]
    datas = [mujoco.MjData(m) for m in models]
    t0 = time.perf_counter()
    for _ in range(steps):
        for m, d in zip(models, datas, strict=True):
            mujoco.mj_step(m, d)
            mujoco.mj_step(m, d)
    return n * steps / (time.perf_counter() - t0)


def run_task(n: int, steps: int, self_filter: bool = True) -> float:
    task = HriTask(n, TaskConfig() if self_filter else TaskConfig(self_filter=None))
    rng = np.random.default_rng(0)
    task.reset(np.arange(n), rng)
    expert = ScriptedExpert(task.physics.start)
    obs = task.observation()
    elapsed = 0.0
    for _ in range(steps):
        action = expert(obs)
        t0 = time.perf_counter()
        task.step(action)
        obs = task.observation()
        elapsed += time.perf_counter() - t0
        over = np.flatnonzero(task.step_count >= 300)  # episodes of the env's length
        if len(over):
            t0 = time.perf_counter()
            task.reset(over, rng)
            elapsed += time.perf_counter() - t0
    return n * steps / elapsed


def run_env(n: int, steps: int, backend: str, self_filter: bool = True) -> float:
    config = TaskConfig() if self_filter else TaskConfig(self_filter=None)
    options = dict(config=config, backend=backend)
    env = HriDisassemblyEnv(**options) if n == 1 else HriDisassemblyVectorEnv(n, **options)
    obs, _ = env.reset(seed=0)
    expert = ScriptedExpert(env.task.physics.start)
    elapsed = 0.0
    for _ in range(steps):
        action = expert(obs)
        t0 = time.perf_counter()
        if n == 1:
            obs, _, terminated, truncated, _ = env.step(action[0])
            if terminated or truncated:
                obs, _ = env.reset()
        else:
            obs, *_ = env.step(action)  # resets itself (SAME_STEP)
        elapsed += time.perf_counter() - t0
    env.close()
    return n * steps / elapsed


ROWS = [
    ("mujoco", "2 x mj_step per tick", run_mujoco),
    ("task", "physics, worker, skeleton feed, observation", run_task),
    (
        "task-unfiltered",
        "the same, the feed without its robot self-filter",
        lambda n, steps: run_task(n, steps, self_filter=False),
    ),
    ("env compiled", "Gymnasium env + in-process supervisor", partial(run_env, backend="compiled")),
    ("env numpy", "the same on the numpy executor", partial(run_env, backend="numpy")),
    (
        "env-unfiltered",
        "compiled, the feed without its robot self-filter",
        partial(run_env, backend="compiled", self_filter=False),
    ),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000, help="ticks per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per row")
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    args = parser.parse_args()
    results: dict[tuple[str, int], list[float]] = {}
    for _ in range(args.repeats):
        for name, _, fn in ROWS:
            for n in (1, 8):
                results.setdefault((name, n), []).append(fn(n, args.steps))
    rows = {
        name: {
            "n1_steps_per_s": float(np.median(results[(name, 1)])),
            "n8_env_steps_per_s": float(np.median(results[(name, 8)])),
        }
        for name, _, _ in ROWS
    }
    if args.json:
        print(json.dumps({"rows": rows}, indent=1))
        return
    table = Table(title="HRI simulation: env steps per second (median of runs)")
    for col in ("row", "what", "N = 1", "N = 8 (env-steps/s)", "N = 1 vs task"):
        table.add_column(col, justify="right" if col.startswith(("N", "vs")) else "left")
    task1 = float(np.median(results[("task", 1)]))
    for name, what, _ in ROWS:
        one = float(np.median(results[(name, 1)]))
        eight = float(np.median(results[(name, 8)]))
        table.add_row(name, what, f"{one:,.0f}", f"{eight:,.0f}", f"{one / task1:.2f}x")
    console = Console()
    console.print(table)
    env = rows["env compiled"]
    for what, got, target in (("one environment", env["n1_steps_per_s"], 5000),
                              ("8 environments", env["n8_env_steps_per_s"], 20000)):  # fmt: skip
        verdict = "met" if got >= target else "NOT met"
        console.print(f"target, {what} with the compiled supervisor: >= {target:,}: {verdict}")


if __name__ == "__main__":
    main()
