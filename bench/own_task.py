"""A user's own task, measured: what the supervisor's feedback buys on Gymnasium's Reacher-v5
(the example model `cep_supervisor/models/examples/reacher.toml`) against the environment's own
dense reward. Every column trains the same agent with the same seeds and budget, and every
column is judged by the same model: success is the supervisor's verdict ("Held": the
fingertip within 2 cm of the target for 5 ticks within the episode's 50), on the deterministic
policy alone, no correction executed.

Columns:
- `env`: the environment's own reward (minus the distance, minus the control cost) and its own
  episode ends; the supervisor only judges.
- `evaluative`: the supervisor's constant rewards and penalties (reacher.toml).
- `corrective`: the same, with the supervisor's corrections executed (the executed action is
  stored and learnt from).
- `corrective-imitation`: corrective, and the actor imitates the corrections it was given.
- `graded`: the same conditions with graded values (`reacher_graded.toml`: a reward that is an
  expression over the instances' properties); it needs graded feedback in the model language
  and is skipped, with a note, where the language does not take it yet.
- `shaped`: the constant model plus potential-based shaping (`reacher_shaped.toml`: the
  potential minus the fingertip's distance to the target in centimetres, gamma 0.99, SAC's
  discount), evaluative; skipped likewise where the language has no shaping.
- `shaped-corrective-imitation`: the shaped model in the corrective-imitation mode.

Each run keeps its learning curve and checkpoints in `--out/<column>-<seed>/`; a finished run
(its `result.json` with the settings asked for) is not trained again, so an interrupted study
goes on where it stopped. The last checkpoint of each run is evaluated on `--final-episodes`
episodes of seeds no evaluation during training used.

    nice -n 10 python bench/own_task.py                       # the table in docs/your-own-task.md
    python bench/own_task.py --quick                          # the whole path in a few minutes
    python bench/own_task.py --columns env corrective --seeds 0 1 2 --json
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from cep_supervisor.lang import ModelError, load_model
from cep_supervisor.policies.environments import environments_of
from cep_supervisor.policies.train import Run, evaluate_episodes, load, parse_overrides, train

ENV = "Reacher-v5"
MODEL = "examples/reacher"
GRADED = "examples/reacher_graded"
SHAPED = "examples/reacher_shaped"
FIELDS = "cep_supervisor.models.examples.reacher_fields:fields"
# column: (reward, feedback mode, model)
COLUMNS = {
    "env": ("env", "evaluative", MODEL),
    "evaluative": ("supervisor", "evaluative", MODEL),
    "corrective": ("supervisor", "corrective", MODEL),
    "corrective-imitation": ("supervisor", "corrective-imitation", MODEL),
    "graded": ("supervisor", "evaluative", GRADED),
    "shaped": ("supervisor", "evaluative", SHAPED),
    "shaped-corrective-imitation": ("supervisor", "corrective-imitation", SHAPED),
}
FINAL_SEED = 1_000_000  # past every training evaluation's seeds (10,000 + ...)
LEVELS = (0.1, 0.25, 0.5)  # "steps to a success rate": the first evaluation at or above these


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--columns", nargs="+", choices=list(COLUMNS), default=list(COLUMNS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--agent", choices=["sac", "ddpg", "ppo"], default="sac")
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--envs", type=int, default=4)
    p.add_argument("--eval-every", type=int, default=2_000)
    p.add_argument("--eval-episodes", type=int, default=24)
    p.add_argument("--final-episodes", type=int, default=100)
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="a hyperparameter over the preset's, for every column (default: "
        "updates_per_step=0.25, one gradient update per tick of the 4 environments: what fits "
        "3 seeds of 4 columns into half an hour on 2 shared cores)",
    )
    p.add_argument("--threads", type=int, default=1, help="PyTorch threads (default 1)")
    p.add_argument("--out", type=Path, default=Path("runs/own-task"))
    p.add_argument("--quick", action="store_true", help="a smoke test of the whole path")
    p.add_argument("--json", action="store_true", help="print the results as JSON too")
    p.add_argument(
        "--teacher",
        action="store_true",
        help="only the corrections alone: an agent that always proposes 0, with and without "
        "the corrections executed, over --final-episodes episodes",
    )
    args = p.parse_args(argv)
    args.set = args.set or ["updates_per_step=0.25"]
    if args.quick:
        args.steps, args.eval_every, args.eval_episodes, args.final_episodes = 1_200, 600, 4, 8
        args.seeds = args.seeds[:1]
        args.out = args.out.with_name(args.out.name + "-quick")
    return args


def available(model: str, what: str) -> str | None:
    """None where the model language takes `model`, else why not."""
    try:
        load_model(model)
    except ModelError as exc:
        return f"{what} is not in this build's model language ({exc.diagnostics[0]})"
    return None


def run_of(args, column: str, seed: int) -> Run:
    reward, feedback, model = COLUMNS[column]
    return Run(
        agent=args.agent, feedback=feedback, steps=args.steps, seed=seed, envs=args.envs,
        out=str(args.out / f"{column}-{seed}"), eval_every=args.eval_every,
        eval_episodes=args.eval_episodes, eval_seeds="fixed",
        overrides=parse_overrides(args.set), env=ENV, model=model, fields=FIELDS, reward=reward,
    )  # fmt: skip


def settings(run: Run, final_episodes: int) -> dict:
    return {**asdict(replace(run, out="")), "final_episodes": final_episodes}


def one(run: Run, final_episodes: int, label: str) -> dict:
    """Train (unless a finished run with these settings is there), then evaluate the last
    checkpoint on episodes no training evaluation played."""
    out = Path(run.out)
    kept = out / "result.json"
    wanted = settings(run, final_episodes)
    if kept.exists():
        result = json.loads(kept.read_text())
        if result.get("settings") == wanted:
            print(f"{label}: kept from {kept}", flush=True)
            return result
    started = time.perf_counter()

    def progress(status, row):
        if row is not None:
            print(
                f"{label}: step {status.step}: eval success {row['eval_success']:.0%}, "
                f"train success {row['train_success']:.0%}, {row['corrected']} corrected steps, "
                f"{row['sps']:.0f} steps/s",
                flush=True,
            )

    summary = train(run, progress=progress)
    agent, _, scale = load(out / "last.pt")
    final = evaluate_episodes(
        agent, scale, final_episodes, FINAL_SEED, envs=8, environments=environments_of(run)
    )
    with open(out / "learning_curve.csv", newline="") as f:
        curve = [
            (int(r["step"]), float(r["eval_success"]), int(r["corrected"]))
            for r in csv.DictReader(f)
        ]
    result = {
        "settings": wanted,
        "final_success": final.rate(),
        "final_return": float(np.mean([e.ret for e in final.episodes])),
        "best_eval": summary["best_success"],
        "curve": curve,
        "episodes": summary["episodes"],
        "corrected": curve[-1][2] if curve else 0,
        "seconds": round(time.perf_counter() - started, 1),
    }
    kept.write_text(json.dumps(result, indent=1))
    print(f"{label}: final success {result['final_success']:.0%} "
          f"({final_episodes} episodes), {result['seconds']:.0f} s", flush=True)  # fmt: skip
    return result


def teacher(episodes: int) -> dict[str, float]:
    """The success rate of an agent that always proposes 0, with the model's corrections
    executed and without: how good a controller the corrections alone are."""
    from cep_supervisor.adapters.sim.agent import run_episodes
    from cep_supervisor.policies.usercode import load_fields_function
    from cep_supervisor.policies.wrapper import SupervisorVectorEnv

    out = {}
    for corrective in (True, False):
        env = SupervisorVectorEnv(ENV, 8, MODEL, fields=load_fields_function(FIELDS),
                                  corrective=corrective)  # fmt: skip
        try:
            summary = run_episodes(env, lambda obs: np.zeros((len(obs), 2)), episodes, seed=0)
        finally:
            env.close()
        out["corrections executed" if corrective else "no corrections"] = summary.rate()
    return out


def steps_to(curve, level: float):
    return next((step for step, success, _ in curve if success >= level), None)


def table(results: dict, args) -> str:
    """Markdown: per column, the final success (mean and per seed), the best training
    evaluation, and the steps at which the evaluations first reached each level."""
    head = ["column", "final success (mean)", "per seed", "best eval (mean)"]
    head += [f"steps to {int(level * 100)} %" for level in LEVELS]
    head += ["corrected steps (mean)"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for column, runs in results.items():
        if isinstance(runs, str):
            lines.append(f"| {column} | {runs} |" + " |" * (len(head) - 2))
            continue
        finals = [r["final_success"] for r in runs.values()]
        cells = [
            column,
            f"{np.mean(finals):.0%} +- {np.std(finals):.0%}",
            ", ".join(f"{f:.0%}" for f in finals),
            f"{np.mean([r['best_eval'] for r in runs.values()]):.0%}",
        ]
        for level in LEVELS:
            reached = [steps_to(r["curve"], level) for r in runs.values()]
            cells.append(", ".join("-" if s is None else f"{s // 1000}k" for s in reached))
        cells.append(f"{np.mean([r['corrected'] for r in runs.values()]):.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse(argv)
    torch.set_num_threads(args.threads)  # on 2 shared cores, 2 threads thrash (docs)
    if args.teacher:
        for name, rate in teacher(args.final_episodes).items():
            print(f"an agent proposing 0, {name}: success {rate:.0%} of {args.final_episodes}")
        return 0
    results: dict = {}
    jobs = [(c, s) for c in args.columns for s in args.seeds]
    why_not = {GRADED: available(GRADED, "graded feedback"), SHAPED: available(SHAPED, "shaping")}
    for k, (column, seed) in enumerate(jobs, 1):
        model = COLUMNS[column][2]
        if why_not.get(model):
            results[column] = f"skipped: {why_not[model]}"
            continue
        label = f"[{k}/{len(jobs)}] {column} seed {seed}"
        results.setdefault(column, {})[seed] = one(
            run_of(args, column, seed), args.final_episodes, label
        )
    print()
    print(
        f"{args.agent} on {ENV}, {args.steps} steps, seeds {args.seeds}, "
        f"--set {' '.join(args.set)}; success: the supervisor's verdict ({MODEL}), the "
        f"last checkpoint's policy alone over {args.final_episodes} episodes"
    )
    print(table(results, args))
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
