"""The paper's claim on the reference task, by a protocol fixed before its runs: does corrective
feedback make SAC, DDPG and PPO learn the HRI disassembly task faster and better than
evaluative feedback alone? docs/results.md states the protocol and shows the result.

    python bench/reproduce.py              # the whole study: trains what is missing, then reports
    python bench/reproduce.py --agents ppo # only PPO's runs now (the report waits for all)
    python bench/reproduce.py --report     # the table and figure again from the kept runs
    python bench/reproduce.py --quick      # the whole path, small, in about a minute

Every run is kept under its settings and the code's version (a fingerprint of what the code
does: `code_version`), so a stopped study goes on where it stopped, and a run made by other
code or other settings is trained again instead of being mixed into the table. A finished
run's learning curve and final evaluation are copied to docs/results/runs/, which is what
`--report` (and a fresh clone) makes the table from.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import shutil
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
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
    TimeRemainingColumn,  # noqa: E402
)
from rich.table import Table  # noqa: E402

from cep_supervisor.policies.train import Run, evaluate_episodes, load, train  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RECORD = ROOT / "docs" / "results"  # the kept runs (runs/), the table, the figure


@dataclass(frozen=True)
class Protocol:
    """What is run and how it is measured: docs/results.md, "Protocol"."""

    agents: tuple[str, ...] = ("sac", "ddpg", "ppo")
    modes: tuple[str, ...] = ("evaluative", "corrective", "corrective-imitation", "intervention")
    baseline: str = "evaluative"
    seeds: int = 5
    budget: dict = field(default_factory=lambda: {"sac": 60_000, "ddpg": 60_000, "ppo": 200_000})
    eval_every: dict = field(default_factory=lambda: {"sac": 2_500, "ddpg": 2_500, "ppo": 10_000})
    eval_episodes: int = 50  # the same episodes at every evaluation (seeds 10,000 on)
    final_episodes: int = 200  # of the last checkpoint, on episodes no evaluation played
    final_seed: int = 1_000_000
    envs: int = 4
    level: float = 0.9  # measure B: this share of the baseline's mean final success
    window: int = 3  # measure B: the moving average over this many evaluations
    bootstrap: int = 10_000  # resamples of the seeds for the confidence intervals

    def run(self, agent: str, mode: str, seed: int, out: Path) -> Run:
        return Run(
            agent=agent,
            feedback=mode,
            steps=self.budget[agent],
            seed=seed,
            envs=self.envs,
            out=str(out / f"{agent}-{mode}-{seed}"),
            eval_every=self.eval_every[agent],
            eval_episodes=self.eval_episodes,
            eval_seeds="fixed",
        )


STUDY = Protocol()
QUICK = Protocol(
    agents=("sac", "ppo"),
    modes=("evaluative", "corrective"),
    seeds=2,
    budget={"sac": 1_024, "ppo": 4_096},
    eval_every={"sac": 512, "ppo": 2_048},
    eval_episodes=2,
    final_episodes=4,
    envs=2,
    bootstrap=200,
)

# the paper's Table 2 / section 5.4: steps to stabilise (evaluative, corrective), success
PAPER = {
    "sac": ("120k", "60k", "97.3 %"),
    "ddpg": ("80k", "40k", "86.5 %"),
    "ppo": ("> 200k", "60k", "94.8 %"),
}
# seconds per environment step of a run with two at a time on a 2-core machine, evaluations
# included: orders the jobs, longest first, and weighs the progress bar
COST = {"sac": 1 / 120, "ddpg": 1 / 150, "ppo": 1 / 700}


# ----------------------------------------------------------------------- the code's version
# A tiny training run of each agent and mode (and one evaluation episode): the fingerprint of
# its learning curve and final weights changes when any code a run depends on changes what it
# does (the simulation, the supervisor, the agent, the training loop), and not when code is
# only moved or renamed. Kept per source tree, so it is made once for each version of the code.
PROBE = {
    "sac": {"learning_starts": 64, "batch": 32},
    "ddpg": {"learning_starts": 64, "batch": 32},
    "ppo": {"rollout": 128, "minibatch": 32, "epochs": 2},
}


def source_hash() -> str:
    """The installed package's files (lang, engine, service, models, adapters, policies)."""
    import cep_supervisor

    digest = hashlib.sha256()
    base = Path(cep_supervisor.__file__).parent
    packages = [
        base,
        Path(cep_supervisor.adapters.__file__).parent,
        Path(cep_supervisor.policies.__file__).parent,
    ]
    for package in packages:
        for path in sorted(package.rglob("*")):
            if path.is_file() and path.suffix in (".py", ".toml", ".lark", ".jsonl"):
                digest.update(str(path.relative_to(package.parent)).encode())
                digest.update(path.read_bytes())
    return digest.hexdigest()


def behaviour(agent: str, mode: str) -> str:
    """The fingerprint of what a probe run of this agent and mode does."""
    import cep_supervisor.policies.train  # noqa: F401  (so that its adapters are importable)

    digest = hashlib.sha256()
    with tempfile.TemporaryDirectory() as tmp:
        train(
            Run(
                agent=agent,
                feedback=mode,
                steps=256,
                envs=2,
                seed=0,
                out=tmp,
                eval_every=256,
                eval_episodes=1,
                overrides=PROBE[agent],
            )
        )
        with open(Path(tmp) / "learning_curve.csv", newline="") as f:
            rows = [{k: v for k, v in row.items() if k != "sps"} for row in csv.DictReader(f)]
        digest.update(json.dumps(rows, sort_keys=True).encode())
        state = torch.load(Path(tmp) / "last.pt", weights_only=True)["state"]
        for name, tensor in sorted(flatten(state).items()):
            digest.update(name.encode())
            digest.update(np.round(tensor.double().numpy(), 6).tobytes())
    return digest.hexdigest()[:16]


def flatten(state: dict, prefix: str = "") -> dict[str, torch.Tensor]:
    out = {}
    for key, value in state.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = torch.as_tensor(value)
    return out


def code_versions(cells, cache: Path, console: Console) -> dict[tuple[str, str], str]:
    """{(agent, mode): fingerprint} for the cells asked for, made once per source tree."""
    tree = source_hash()
    kept = json.loads(cache.read_text()) if cache.exists() else {}
    known = kept.get(tree, {})
    missing = [c for c in cells if f"{c[0]}/{c[1]}" not in known]
    if missing:
        console.print(f"the code's version: {len(missing)} probe runs (once per source tree)")
        for agent, mode in missing:
            known[f"{agent}/{mode}"] = behaviour(agent, mode)
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps({tree: known}, indent=1))
    return {c: known[f"{c[0]}/{c[1]}"] for c in cells}


# --------------------------------------------------------------------------------- the runs
def key_of(run: Run, code: str, protocol: Protocol) -> dict:
    """What a kept run must have been made with to count: its settings, the code's version,
    and how its last checkpoint was evaluated."""
    # where a run is written, the directory it was started from and the engine's executor
    # (both give the same answers: tests/test_golden_replay.py) do not change what it does
    settings = {k: v for k, v in asdict(run).items() if k not in ("out", "workdir", "backend")}
    return {
        "run": settings,
        "code": code,
        "final_episodes": protocol.final_episodes,
        "final_seed": protocol.final_seed,
    }


def kept_result(name: str, key: dict, folders) -> dict | None:
    """The result of a finished run with this key, in the first of `folders` that has it."""
    for folder in folders:
        path = folder / name / "result.json"
        if path.exists():
            result = json.loads(path.read_text())
            if result.get("key") == key and (folder / name / "learning_curve.csv").exists():
                return result | {"folder": str(folder / name)}
    return None


def train_and_evaluate(job: tuple) -> dict:
    """One run in a worker: train it, then evaluate its last checkpoint on the final episodes;
    `result.json` marks it finished."""
    torch.set_num_threads(1)  # two runs share the two cores
    run, key, protocol = job
    started = time.perf_counter()
    train(run)
    trained = time.perf_counter() - started
    agent, _, scale = load(Path(run.out) / "last.pt")
    summary = evaluate_episodes(
        agent,
        scale,
        protocol.final_episodes,
        seed=protocol.final_seed,
        envs=min(8, protocol.final_episodes),
    )
    result = {
        "key": key,
        "final_success": summary.rate(),
        "failures": summary.failures(),
        "seconds": {
            "training": round(trained, 1),
            "final": round(time.perf_counter() - started - trained, 1),
        },
    }
    (Path(run.out) / "result.json").write_text(json.dumps(result, indent=1))
    return result | {"folder": run.out}


def run_jobs(jobs: list, jobs_at_once: int, console: Console) -> list[dict]:
    """Train the jobs, the longest first, two at a time by default, with a progress bar; their
    results in the order of `jobs`."""
    columns = (
        TextColumn("training"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
    )
    cost = [job[0].steps * COST.get(job[0].agent, 1e-3) for job in jobs]
    results = [None] * len(jobs)
    context = get_context("spawn")
    with (
        ProcessPoolExecutor(jobs_at_once, mp_context=context) as pool,
        Progress(*columns, console=console) as progress,
    ):
        bar = progress.add_task("training", total=sum(cost) or 1)
        order = sorted(range(len(jobs)), key=lambda k: -cost[k])
        futures = {pool.submit(train_and_evaluate, jobs[k]): k for k in order}
        for future in as_completed(futures):
            k = futures[future]
            result = future.result()
            run = jobs[k][0]
            progress.console.print(
                f"{run.agent} {run.feedback} seed {run.seed}: final success "
                f"{result['final_success']:.1%} ({result['seconds']})"
            )
            progress.advance(bar, cost[k])
            results[k] = result
    return results


# ----------------------------------------------------------------------------- the measures
def curve(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """(steps, evaluation success) of a run's learning_curve.csv."""
    with open(Path(folder) / "learning_curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return (
        np.array([int(r["step"]) for r in rows]),
        np.array([float(r["eval_success"]) for r in rows]),
    )


def smoothed(steps: np.ndarray, success: np.ndarray, window: int):
    """(steps, moving average of `window` evaluations ending at each of those steps)."""
    if len(success) < window:
        return steps[:0], success[:0]
    return steps[window - 1 :], np.convolve(success, np.ones(window) / window, mode="valid")


def first_reaching(smooth: tuple[np.ndarray, np.ndarray], level: float, budget: int) -> int:
    """The first step at which a smoothed curve reaches `level`; the budget where it never
    does."""
    steps, values = smooth
    hit = np.flatnonzero(values >= level - 1e-12)
    return int(steps[hit[0]]) if len(hit) else budget


def mean_interval(values, resamples: int, rng) -> tuple[float, float]:
    """The 95 % percentile bootstrap interval of the mean of `values` (the seeds)."""
    values = np.asarray(values, dtype=np.float64)
    means = values[rng.integers(0, len(values), (resamples, len(values)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def speed_ratios(base: list, seeds: list, protocol: Protocol, budget: int, rng) -> np.ndarray:
    """Measure B's ratio over resamples of both cells' seeds, the target level recomputed from
    each resample of the baseline."""
    ratios = np.empty(protocol.bootstrap)
    for r in range(protocol.bootstrap):
        b = [base[k] for k in rng.integers(0, len(base), len(base))]
        m = [seeds[k] for k in rng.integers(0, len(seeds), len(seeds))]
        level = protocol.level * np.mean([s["final_success"] for s in b])
        reach = [[first_reaching(s["smooth"], level, budget) for s in group] for group in (b, m)]
        ratios[r] = np.median(reach[1]) / np.median(reach[0])
    return ratios


def measures(cells: dict, protocol: Protocol) -> dict:
    """Per (agent, mode): measure A, the last checkpoint's final success, mean over seeds;
    measure B, the median over seeds of the first step at which a seed's smoothed evaluation
    curve reaches `level` x the baseline's mean final success, over the baseline's median;
    each with its 95 % bootstrap interval over the seeds. `cells[agent, mode]` is a list of
    per-seed dicts with `final_success`, `failures`, `steps` and `success` (the curve)."""
    rng = np.random.default_rng(0)
    for seeds in cells.values():
        for s in seeds:
            s["smooth"] = smoothed(s["steps"], s["success"], protocol.window)
    out = {}
    for agent in protocol.agents:
        base, budget = cells[agent, protocol.baseline], protocol.budget[agent]
        target = protocol.level * np.mean([s["final_success"] for s in base])
        base_median = np.median([first_reaching(s["smooth"], target, budget) for s in base])
        for mode in protocol.modes:
            seeds = cells[agent, mode]
            final = np.array([s["final_success"] for s in seeds])
            reached = [first_reaching(s["smooth"], target, budget) for s in seeds]
            ratios = speed_ratios(base, seeds, protocol, budget, rng)
            failures = sum((Counter(s["failures"]) for s in seeds), Counter())
            out[agent, mode] = {
                "final_mean": float(final.mean()),
                "final_ci": mean_interval(final, protocol.bootstrap, rng),
                "final_each": final.tolist(),
                "target": float(target),
                "reached_each": reached,
                "reached_median": float(np.median(reached)),
                "speed_ratio": float(np.median(reached) / base_median),
                "speed_ci": (float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))),
                "failures": dict(failures.most_common()),
            }
    return out


# ------------------------------------------------------------------------------- the report
def goal_met(row: dict, mode: str, protocol: Protocol) -> str:
    if mode == protocol.baseline:
        return ""
    return "met" if row["final_mean"] >= 0.9 and row["speed_ratio"] <= 0.5 else "not met"


def report(cells: dict, protocol: Protocol, out: Path, console: Console, notes: dict) -> None:
    """The table (table.md, beside the paper's numbers, and on the console), the figure
    (curves.png: mean and 95 % band of the evaluation curves, a panel per agent) and every
    number (summary.json)."""
    rows = measures(cells, protocol)
    table = Table(title="the policy alone: final success (A) and speed against evaluative (B)")
    for col in (
        "agent",
        "mode",
        "A: final success",
        "95 % CI",
        "B: steps to level",
        "B: ratio",
        "95 % CI",
        "goal",
    ):
        table.add_column(col)
    md = [
        "| agent | mode | A: final success, mean over seeds [95 % CI] | each seed | "
        "B: median steps to the level | B: ratio to evaluative [95 % CI] | goal | paper |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for (agent, mode), row in rows.items():
        a_ci, b_ci = row["final_ci"], row["speed_ci"]
        cells_text = (
            f"{row['final_mean']:.1%}",
            f"[{a_ci[0]:.1%}, {a_ci[1]:.1%}]",
            f"{row['reached_median']:,.0f}",
            f"{row['speed_ratio']:.2f}",
            f"[{b_ci[0]:.2f}, {b_ci[1]:.2f}]",
            goal_met(row, mode, protocol),
        )
        table.add_row(agent, mode, *cells_text)
        paper = PAPER.get(agent, ("", "", ""))
        says = {
            "evaluative": f"stabilised {paper[0]}",
            "corrective": f"stabilised {paper[1]}, success {paper[2]}",
        }.get(mode, "")
        each = ", ".join(f"{v:.0%}" for v in row["final_each"])
        md.append(
            f"| {agent.upper()} | {mode} | {cells_text[0]} {cells_text[1]} | {each} | "
            f"{cells_text[2]} | {cells_text[3]} {cells_text[4]} | {cells_text[5]} | "
            f"{says} |"
        )
    md += [
        "",
        "The level of measure B, per agent: "
        + ", ".join(
            f"{agent.upper()} {rows[agent, protocol.baseline]['target']:.1%}"
            for agent in protocol.agents
        )
        + ".",
        "",
        "What ended the failed final episodes (all seeds):",
        "",
    ]
    md += [
        f"- {agent.upper()} {mode}: "
        + (", ".join(f"{why} {n}" for why, n in row["failures"].items()) or "none")
        for (agent, mode), row in rows.items()
    ]
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text("\n".join(md) + "\n")
    figure(cells, protocol, out / "curves.png")
    summary = {
        "protocol": asdict(protocol),
        "notes": notes,
        "rows": [{"agent": a, "mode": m, **row} for (a, m), row in rows.items()],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    console.print(table)
    console.print(f"{out / 'table.md'}, {out / 'curves.png'}, {out / 'summary.json'}")


def figure(cells: dict, protocol: Protocol, path: Path) -> None:
    """Mean evaluation success over the seeds and its 95 % bootstrap band, per agent."""
    rng = np.random.default_rng(0)
    fig, axes = plt.subplots(
        1, len(protocol.agents), figsize=(5 * len(protocol.agents), 3.8), squeeze=False
    )
    for k, agent in enumerate(protocol.agents):
        ax = axes[0, k]
        for mode in protocol.modes:
            seeds = cells[agent, mode]
            n = min(len(s["steps"]) for s in seeds)
            values = np.array([s["success"][:n] for s in seeds])
            picks = rng.integers(0, len(values), (1000, len(values)))
            band = np.percentile(values[picks].mean(axis=1), [2.5, 97.5], axis=0)
            steps = seeds[0]["steps"][:n]
            ax.plot(steps, 100 * values.mean(axis=0), label=mode)
            ax.fill_between(steps, 100 * band[0], 100 * band[1], alpha=0.15)
        ax.set_title(f"{agent.upper()} ({len(cells[agent, protocol.baseline])} seeds)")
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[0, 0].set_ylabel("evaluation success (%), the policy alone")
    fig.suptitle("mean over seeds, 95 % bootstrap band")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------- command
def parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the whole path, small (a minute)")
    parser.add_argument(
        "--report", action="store_true", help="no training: the table and figure from the kept runs"
    )
    parser.add_argument(
        "--agents",
        nargs="+",
        choices=STUDY.agents,
        help="train only these agents' runs now (default: all)",
    )
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at a time")
    parser.add_argument(
        "--out", type=Path, help="where runs are trained (default runs/reproduce, or -quick)"
    )
    args = parser.parse_args()
    args.protocol = QUICK if args.quick else STUDY
    if args.out is None:
        args.out = ROOT / "runs" / ("reproduce-quick" if args.quick else "reproduce")
    # what is kept (the record a report is made from): docs/results for the study
    args.record = args.out / "record" if args.quick else RECORD
    return args


def main() -> None:
    args = parse()
    protocol, console, started = args.protocol, Console(), time.perf_counter()
    names = {
        (a, m, s): f"{a}-{m}-{s}"
        for a in protocol.agents
        for m in protocol.modes
        for s in range(protocol.seeds)
    }
    kept_runs = args.record / "runs"
    if args.report:
        results = {cell: kept_any(cell, kept_runs / name, protocol) for cell, name in names.items()}
        notes = {"made_from": "the kept runs"}
    else:
        training = [c for c in names if args.agents is None or c[0] in args.agents]
        codes = code_versions(
            sorted({c[:2] for c in names}), args.out / "code-versions.json", console
        )
        results, jobs, cells_of_jobs = {}, [], []
        for cell, name in names.items():
            run = protocol.run(*cell, args.out)
            key = key_of(run, codes[cell[:2]], protocol)
            results[cell] = kept_result(name, key, (args.out, kept_runs))
            if results[cell] is None and cell in training:
                jobs.append((run, key, protocol))
                cells_of_jobs.append(cell)
        kept = sum(r is not None for r in results.values())
        console.print(f"{kept} runs kept, {len(jobs)} to train")
        if jobs:
            results.update(zip(cells_of_jobs, run_jobs(jobs, args.jobs, console), strict=True))
        for cell, result in results.items():
            if result is not None:
                keep(Path(result["folder"]), kept_runs / names[cell])
        notes = {
            "code_versions": {f"{a}/{m}": v for (a, m), v in codes.items()},
            "this_invocation_s": round(time.perf_counter() - started, 1),
        }
    missing = [names[c] for c, r in results.items() if r is None]
    if missing:
        more = ", ..." if len(missing) > 6 else ""
        console.print(
            f"{len(missing)} runs not finished yet ({', '.join(missing[:6])}{more}): "
            "no report until all are"
        )
        raise SystemExit(0 if not args.report else 1)
    cells = {}
    for (agent, mode, _seed), result in results.items():
        steps, success = curve(Path(result["folder"]))
        cells.setdefault((agent, mode), []).append(
            {
                "final_success": result["final_success"],
                "failures": result["failures"],
                "steps": steps,
                "success": success,
            }
        )
    notes["training_s"] = round(
        sum(r["seconds"]["training"] + r["seconds"]["final"] for r in results.values()), 1
    )
    report(cells, protocol, args.record, console, notes)


def kept_any(cell: tuple, folder: Path, protocol: Protocol) -> dict | None:
    """A kept run for --report: made with the protocol's settings, by whichever code (the
    report's notes say which versions)."""
    path = folder / "result.json"
    if not path.exists():
        return None
    result = json.loads(path.read_text())
    wanted = key_of(protocol.run(*cell, folder.parent), result["key"].get("code"), protocol)
    return result | {"folder": str(folder)} if result["key"] == wanted else None


def keep(folder: Path, kept: Path) -> None:
    """A finished run's learning curve and result, copied to the record."""
    if folder.resolve() == kept.resolve():
        return
    kept.mkdir(parents=True, exist_ok=True)
    for name in ("learning_curve.csv", "result.json"):
        shutil.copyfile(folder / name, kept / name)


if __name__ == "__main__":
    main()
