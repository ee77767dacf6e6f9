"""The paper's experiment (section 5.4, Fig. 6, Table 2) on our simulation: every agent x every
feedback mode x several seeds, learning curves as mean and standard deviation, the step at
which each curve stabilised, and repeated evaluations of the best checkpoint.

"Stabilised": the mean evaluation-success curve (over seeds) is smoothed with a moving
average of 3 evaluations; its final value is the mean of the last 3 smoothed points; the
curve stabilised at the first evaluation step from which the smoothed curve stays within 5
points of that final value. It has not stabilised within the budget ("-" in the table,
"> budget" in docs/results.md) when its final value is under 50 % (it has not learned the
task) or when it still moves at the end (the last 3 smoothed points span more than 5 points:
a steady climb would otherwise "stabilise" at its third-last point).

The budget fits the four modes of the comparison in 2 hours on a 2-core machine with 2 jobs (all
five: about 2 h 25 min): 40k environment steps for SAC and DDPG (one gradient update per environment
step), 150k for PPO (on-policy, about 8x cheaper per step). A run that finished has a
`result.json` in its folder (with the settings it ran with) and is not trained again while
those settings are asked for, so an interrupted experiment goes on where it stopped; a run
made with other settings is trained again.

The best checkpoint of each agent and mode is evaluated on seeds that no evaluation during
training used (those are 10,000 + step), so that the episodes it was picked on do not count.

    python bench/reproduce.py                 # 3 agents x 5 modes x 5 seeds, about 145 min
    python bench/reproduce.py --quick         # a smoke test of the whole path: a minute
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import (  # noqa: E402
    BarColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table  # noqa: E402

from cep_supervisor.policies.modes import MODES  # noqa: E402
from cep_supervisor.policies.presets import ACTION_RANGES, EVAL_SEEDS  # noqa: E402
from cep_supervisor.policies.train import (  # noqa: E402
    Run,
    agent_config,
    checked_overrides,
    evaluate_episodes,
    load,
    parse_overrides,
    train,
)

AGENTS = ("sac", "ddpg", "ppo")
STEPS = {"sac": 40_000, "ddpg": 40_000, "ppo": 150_000}
EVAL_EVERY = {"sac": 2_500, "ddpg": 2_500, "ppo": 10_000}
# seconds per environment step with two jobs on this machine: orders the jobs, longest first,
# and weighs the progress bar
COST = {"sac": 1 / 180, "ddpg": 1 / 230, "ppo": 1 / 1600}
WINDOW, BAND, LEARNED = 3, 0.05, 0.5
FINAL_SEED = 1_000_000  # the final evaluations' first seed: past every training evaluation's


# the paper's Table 2 / section 5.4: steps to stabilise (evaluative, corrective), success
PAPER = {"sac": ("120k", "60k", "97.3 %"), "ddpg": ("80k", "40k", "86.5 %"),
         "ppo": ("> 200k", "60k", "94.8 %")}  # fmt: skip
CURVES = ("eval_success", "train_success")  # the policy alone; training, corrections executed


def curve(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(steps, {curve name: values}) of a learning_curve.csv."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    steps = np.array([int(r["step"]) for r in rows])
    return steps, {k: np.array([float(r[k]) for r in rows]) for k in CURVES}


def stabilised(steps: np.ndarray, mean: np.ndarray) -> int | None:
    """The first step from which the smoothed mean stays within BAND of its final value;
    None when the curve is too short to say, ends under LEARNED (it never learned) or still
    moves over its last WINDOW smoothed points."""
    if len(mean) < WINDOW:
        return None
    smooth = np.convolve(mean, np.ones(WINDOW) / WINDOW, mode="valid")
    final = smooth[-WINDOW:].mean()
    if final < LEARNED:
        return None
    if np.ptp(smooth[-WINDOW:]) > BAND:
        return None  # still rising or falling at the end of the budget
    inside = np.abs(smooth - final) <= BAND
    for i in range(len(smooth)):
        if inside[i:].all():
            return int(steps[i + WINDOW - 1])
    return None


def reached(steps: np.ndarray, mean: np.ndarray, level: float = LEARNED) -> int | None:
    """The first step at which the smoothed mean reaches `level` (None: never): how fast a
    curve gets to a working policy, whether or not it levels off within the budget."""
    if len(mean) < WINDOW:
        return None
    smooth = np.convolve(mean, np.ones(WINDOW) / WINDOW, mode="valid")
    hit = np.flatnonzero(smooth >= level)
    return int(steps[hit[0] + WINDOW - 1]) if len(hit) else None


def one_thread() -> None:
    """The jobs share the cores: one torch thread each, not each job on every core."""
    torch.set_num_threads(1)


def settings(run: Run) -> dict:
    """What a finished run must have been made with to be kept: the run's settings and its
    agent's hyperparameters (so that changing a preset trains again)."""
    # the action range as resolved (in the config), not as asked for: `--action-range space`
    # for an agent whose preset says "space" is the same run
    kept = {k: v for k, v in asdict(run).items()
            if k not in ("out", "action_range", "overrides")}  # fmt: skip
    if run.eval_seeds == "by-step":  # the default, from before it could be chosen
        del kept["eval_seeds"]
    if not run.eval_corrected:
        del kept["eval_corrected"]
    kept["config"] = asdict(agent_config(run))
    return kept


def finished(run: Run) -> bool:
    """Whether `run.out` holds this run, finished with the same settings."""
    done = Path(run.out) / "result.json"
    return done.exists() and json.loads(done.read_text()).get("run") == settings(run)


def train_one(run: Run) -> dict:
    """One training run in a worker process; `result.json` marks it finished."""
    started = time.perf_counter()
    result = train(run)
    result["seconds"] = round(time.perf_counter() - started, 1)
    result["run"] = settings(run)
    (Path(run.out) / "result.json").write_text(json.dumps(result))
    return result


def evaluate_best(checkpoint: Path, evaluations: int, episodes: int) -> dict:
    """`evaluations` fresh evaluations of a checkpoint (unseen seeds): their success rates, and
    what ended the failed episodes ("cooperative: On time" ...). Kept beside the checkpoint in
    final_evals.json, so that a report can be made again without them."""
    kept = checkpoint.parent / "final_evals.json"
    key = {"evaluations": evaluations, "episodes": episodes, "first_seed": FINAL_SEED,
           "checkpoint": hashlib.sha256(checkpoint.read_bytes()).hexdigest()}  # fmt: skip
    if kept.exists() and json.loads(kept.read_text())["key"] == key:
        return json.loads(kept.read_text())
    model, _, scale = load(checkpoint)
    success, failures = [], Counter()
    for k in range(evaluations):
        summary = evaluate_episodes(model, scale, episodes, seed=FINAL_SEED + 1000 * k,
                                    envs=min(8, episodes))  # fmt: skip
        success.append(summary.rate())
        failures.update(
            f"{e.scenario.split('-')[0]}: {', '.join(e.ended_by) or e.verdict}"
            for e in summary.episodes
            if e.verdict != "success"
        )
    result = {"key": key, "success": success, "failures": dict(failures.most_common())}
    kept.write_text(json.dumps(result))
    return result


def parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS)
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, help="for every agent (default: STEPS)")
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--action-range", choices=ACTION_RANGES,
                        help="every agent's (default: each agent's preset's)")  # fmt: skip
    parser.add_argument("--set", action="append", metavar="AGENT.NAME=VALUE",
                        help="a hyperparameter over an agent's preset, e.g. "
                        "ppo.imitation_weight=5 (repeatable)")  # fmt: skip
    parser.add_argument("--eval-every", type=int, help="for every agent (default: EVAL_EVERY)")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--eval-seeds", choices=EVAL_SEEDS, default="by-step",
                        help="other episodes at every evaluation (by-step), or the same ones "
                        "every time (fixed)")  # fmt: skip
    parser.add_argument("--eval-corrected", action="store_true",
                        help="also evaluate with the corrections executed (diagnosis)")  # fmt: skip
    parser.add_argument("--final-evals", type=int, default=10, help="evaluations of the best")
    parser.add_argument("--jobs", type=int, default=2, help="training runs at a time")
    parser.add_argument("--out", type=Path, help="default runs/reproduce (--quick: -quick)")
    parser.add_argument("--quick", action="store_true", help="a smoke test of the whole path")
    args = parser.parse_args()
    if args.quick:
        args.agents, args.modes, args.seeds = ["sac", "ppo"], ["evaluative", "corrective"], 2
        args.steps, args.eval_every, args.eval_episodes, args.final_evals = 2048, 1024, 2, 2
        args.envs = 2
    try:
        args.overrides = agent_overrides(args.set)
        for agent in args.agents:  # --action-range against an action_range override
            agent_config(Run(agent=agent, action_range=args.action_range,
                             overrides=args.overrides[agent]))  # fmt: skip
    except ValueError as exc:
        parser.error(str(exc))
    if args.out is None:  # a smoke test, another range or other hyperparameters never mix
        name = "reproduce-quick" if args.quick else "reproduce"  # into the real runs
        if args.action_range is not None:
            name += f"-{args.action_range}"
        if args.eval_seeds != "by-step":
            name += f"-{args.eval_seeds}-eval"
        name += "".join(f"-{agent}.{key}={value}" for agent, kept in args.overrides.items()
                        for key, value in sorted(kept.items()))  # fmt: skip
        args.out = Path("runs") / name
    return args


def agent_overrides(items) -> dict[str, dict]:
    """`--set AGENT.NAME=VALUE` as {agent: {name: value}}, each checked against the agent's
    preset and given its type (a name it has not is an error here, not in a worker an hour
    later; "1e-4" and "0.0001" are the same run)."""
    flat = parse_overrides(items)
    out = {agent: {} for agent in AGENTS}
    for key, value in flat.items():
        agent, dot, name = key.partition(".")
        if not dot or agent not in AGENTS:
            raise ValueError(f"--set {key}={value}: expected AGENT.NAME=VALUE, AGENT one of "
                             f"{', '.join(AGENTS)}")  # fmt: skip
        out[agent][name] = value
    return {agent: checked_overrides(agent_config(Run(agent=agent)), overrides)
            for agent, overrides in out.items()}  # fmt: skip


def run_all(jobs: list, pool, console: Console, title: str) -> list:
    """Run (function, argument, cost, label) jobs on the pool, longest first, with a progress
    bar weighed by cost; the results in the order of `jobs`."""
    results = [None] * len(jobs)
    columns = (TextColumn(title), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
               TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn())  # fmt: skip
    with Progress(*columns, console=console) as progress:
        bar = progress.add_task(title, total=sum(job[2] for job in jobs) or 1)
        order = sorted(range(len(jobs)), key=lambda k: -jobs[k][2])
        futures = {pool.submit(jobs[k][0], jobs[k][1]): k for k in order}
        for future in as_completed(futures):
            k = futures[future]
            results[k] = future.result()
            shown = {key: v for key, v in results[k].items() if key not in ("run", "key")}
            progress.console.print(f"{jobs[k][3]}: {shown}")  # not the settings it was keyed by
            progress.advance(bar, jobs[k][2])
    return results


def main() -> None:
    args = parse()
    console = Console()
    started = time.perf_counter()
    folders, training = {}, []
    for agent in args.agents:
        steps = args.steps or STEPS[agent]
        for mode in args.modes:
            folders[agent, mode] = []
            for seed in range(args.seeds):
                out = args.out / f"{agent}-{mode}-{seed}"
                folders[agent, mode].append(out)
                run = Run(agent=agent, feedback=mode, steps=steps, seed=seed, envs=args.envs,
                          out=str(out), eval_every=args.eval_every or EVAL_EVERY[agent],
                          eval_episodes=args.eval_episodes,
                          action_range=args.action_range,
                          overrides=args.overrides[agent],
                          eval_seeds=args.eval_seeds,
                          eval_corrected=args.eval_corrected)  # fmt: skip
                if finished(run):
                    continue
                training.append((train_one, run, steps * COST[agent], f"{agent} {mode} {seed}"))
    context = get_context("spawn")
    with ProcessPoolExecutor(args.jobs, mp_context=context, initializer=one_thread) as pool:
        if training:
            run_all(training, pool, console, f"training ({len(training)} runs)")
        curves = {key: [curve(r / "learning_curve.csv") for r in runs]
                  for key, runs in folders.items()}  # fmt: skip
        best_seed = {key: int(np.argmax([c[1]["eval_success"].max() for c in cs]))
                     for key, cs in curves.items()}  # fmt: skip
        finals = run_all(
            [(evaluate_best_job, (folders[key][best_seed[key]] / "best.pt", args.final_evals,
              args.eval_episodes), 1.0, f"best of {key[0]} {key[1]}") for key in folders],
            pool, console, "evaluating the best checkpoints",
        )  # fmt: skip
    worker_seconds = sum(
        json.loads((r / "result.json").read_text())["seconds"]
        for runs in folders.values()
        for r in runs
    )
    report(args, curves, best_seed, dict(zip(folders, finals, strict=True)), console,
           {"this_invocation": round(time.perf_counter() - started, 1),
            "training_in_workers": round(worker_seconds, 1)})  # fmt: skip


def evaluate_best_job(job: tuple) -> dict:
    return evaluate_best(*job)


def mean_curves(cs: list) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """The seeds' curves cut to the shortest: (steps, {name: (mean, sample sd)})."""
    n = min(len(c[0]) for c in cs)
    out = {}
    for name in CURVES:
        values = np.array([c[1][name][:n] for c in cs])
        out[name] = values.mean(axis=0), values.std(axis=0, ddof=min(1, len(cs) - 1))
    return cs[0][0][:n], out


def sample_sd(values) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def report(args, curves, best_seed, finals, console: Console, seconds: dict) -> None:
    """The table (also as table.md, beside the paper's numbers), curves.png (the policy alone,
    and the training curve the paper's Fig. 6 shows), curves.csv and summary.json."""
    table = Table(title="agent x feedback mode: evaluation success (the policy alone)")
    for col in (
        "agent",
        "mode",
        "seeds",
        "final (mean ± sd)",
        "stabilised at",
        "training curve stabilised at",
        "eval first at 50 %",
        "best checkpoint, evaluated",
        "best seed",
    ):
        table.add_column(col)  # fmt: skip
    summary, rows = [], []
    md = ["| agent | mode | final eval success, mean ± sd over seeds | stabilised (eval) | "
          "stabilised (training curve) | eval first at 50 % | best checkpoint, "
          f"{args.final_evals} evaluations | paper |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    fig, axes = plt.subplots(
        2, len(args.agents), figsize=(5 * len(args.agents), 7.5), squeeze=False, sharex="col"
    )
    for (agent, mode), cs in curves.items():
        steps, stats = mean_curves(cs)
        mean, sd = stats["eval_success"]
        at = {name: stabilised(steps, m) for name, (m, _) in stats.items()}
        at["half"] = reached(steps, mean)
        for row, name in enumerate(CURVES):
            m, d = stats[name]
            ax = axes[row, args.agents.index(agent)]
            ax.plot(steps, 100 * m, label=mode)
            # a success rate's band stays within 0..100 %
            low, high = np.clip(100 * (m - d), 0, 100), np.clip(100 * (m + d), 0, 100)
            ax.fill_between(steps, low, high, alpha=0.15)
        rows += [(agent, mode, int(s), round(float(m), 4), round(float(d), 4))
                 for s, m, d in zip(steps, mean, sd, strict=True)]  # fmt: skip
        best = finals[agent, mode]["success"]
        summary.append({
            "agent": agent, "mode": mode, "seeds": len(cs), "steps": int(steps[-1]),
            "final_mean": float(mean[-1]), "final_sd": float(sd[-1]),
            "stabilised": at["eval_success"], "stabilised_training": at["train_success"],
            "first_at_half": at["half"],
            "best_eval_mean": float(np.mean(best)), "best_eval_sd": sample_sd(best),
            "best_evals": best, "best_seed": best_seed[agent, mode],
            "best_failures": finals[agent, mode]["failures"],
        })  # fmt: skip
        when = {k: "-" if v is None else f"{v:,}" for k, v in at.items()}
        cells = (f"{mean[-1]:.1%} ± {sd[-1]:.1%}", when["eval_success"], when["train_success"],
                 when["half"], f"{np.mean(best):.1%} ± {sample_sd(best):.1%}")  # fmt: skip
        table.add_row(agent, mode, str(len(cs)), *cells, str(best_seed[agent, mode]))
        paper = PAPER[agent]
        paper_says = {"evaluative": f"stabilised {paper[0]}",
                      "corrective": f"stabilised {paper[1]}, success {paper[2]}"}  # fmt: skip
        paper_says = paper_says.get(mode, "")
        md.append(f"| {agent.upper()} | {mode} | " + " | ".join(cells) + f" | {paper_says} |")
    for k, agent in enumerate(args.agents):
        axes[0, k].set_title(agent.upper())
        axes[1, k].set_xlabel("environment steps")
        for row in range(2):  # steps in thousands: a single agent's narrow plot stays legible
            axes[row, k].xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
            axes[row, k].set_ylim(0, 102)
            axes[row, k].grid(alpha=0.3)
            axes[row, k].legend(fontsize=8)
    axes[0, 0].set_ylabel("evaluation success (%), the policy alone")
    axes[1, 0].set_ylabel("training success (%), last 50 episodes")
    fig.suptitle("mean ± sd over seeds")
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "curves.png", dpi=110)
    with open(args.out / "curves.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("agent", "mode", "step", "eval_mean", "eval_sd"))
        writer.writerows(rows)
    md += ["", "What ended the failed episodes of each best checkpoint (all its evaluations):", ""]
    md += [f"- {row['agent'].upper()} {row['mode']}: " + (", ".join(
        f"{why} {count}" for why, count in row["best_failures"].items()) or "none")
        for row in summary]  # fmt: skip
    (args.out / "table.md").write_text("\n".join(md) + "\n")
    (args.out / "summary.json").write_text(
        json.dumps({"seconds": seconds, "rows": summary}, indent=1)
    )
    console.print(table)
    console.print(f"{seconds}; {args.out / 'curves.png'}, {args.out / 'table.md'}, "
                  f"{args.out / 'summary.json'}")  # fmt: skip


if __name__ == "__main__":
    main()
