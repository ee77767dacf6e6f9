"""Why corrective feedback helps an agent or does not: a table of the diagnostic columns of
training runs' learning curves (docs/policies.md, "The learning curve"), per agent and mode,
averaged over seeds, early and late in training.

    python bench/diagnose.py runs/diagnosis            # a folder of <agent>-<mode>-<seed> runs
    python bench/diagnose.py runs/diagnosis --json
    python bench/diagnose.py runs/diagnosis --markdown   # the late columns, as docs/results.md

Columns: the evaluation's success of the policy alone and with the corrections executed on the
same episodes (`eval_corrected_success`, where the runs were made with it), the share of
training steps with a correction executed and offered, on the policy alone's evaluation
ticks the share with a correction offered and of hinted components the share its action
already went the hinted way, the critic's Q gap (executed correction minus the policy's own
action, on corrected samples) and the policy's squared distance to the corrections, and what
ended the failed evaluation episodes. "Early" is the first third of the evaluations, "late"
the last third.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

COLUMNS = {  # name in the table: (column of learning_curve.csv, or a loss entry ("loss:KEY"))
    "eval alone": "eval_success",
    "eval corrected": "eval_corrected_success",
    "corrected share": "corrected_share",
    "offered share": "offered_share",
    "eval offered": "eval_offered",
    "hint agree": "eval_hint_agree",
    "q gap": "loss:q_gap",
    "to correction": "loss:to_correction",
}


def value(row: dict, column: str) -> float:
    if column.startswith("loss:"):
        entries = dict(kv.split("=") for kv in row["loss"].split(";") if "=" in kv)
        text = entries.get(column[5:], "")
    else:
        text = row.get(column, "")
    return float(text) if text not in ("", None) else float("nan")


def third(rows: list, which: str) -> list:
    k = max(1, len(rows) // 3)
    return rows[:k] if which == "early" else rows[-k:]


def failures(rows: list) -> Counter:
    out = Counter()
    for row in rows:
        for item in filter(None, row.get("eval_failures", "").split(";")):
            why, _, n = item.rpartition("=")
            out[why] += int(n)
    return out


def summarise(folder: Path) -> dict:
    """{(agent, mode): {"seeds": n, "early"/"late": {table column: mean}, "failures": ...}}."""
    runs = defaultdict(list)
    for curve in sorted(folder.glob("*/learning_curve.csv")):
        agent, rest = curve.parent.name.split("-", 1)
        mode = rest.rsplit("-", 1)[0]
        with open(curve, newline="") as f:
            runs[agent, mode].append(list(csv.DictReader(f)))
    out = {}
    for (agent, mode), seeds in sorted(runs.items()):
        cell = {"seeds": len(seeds)}
        for which in ("early", "late"):
            picked = [row for rows in seeds for row in third(rows, which)]
            cell[which] = {
                name: float(np.nanmean([value(r, c) for r in picked]))
                if any(np.isfinite(value(r, c)) for r in picked)
                else None
                for name, c in COLUMNS.items()
            }
        late = [row for rows in seeds for row in third(rows, "late")]
        cell["failures_late"] = dict(failures(late).most_common(4))
        out[f"{agent}/{mode}"] = cell
    return out


def markdown(cells: dict) -> str:
    """Late in training, one row per agent and mode (shares in %)."""
    names = list(COLUMNS)
    lines = [
        "| agent / mode | seeds | " + " | ".join(names) + " |",
        "| --- | --- |" + " --- |" * len(names),
    ]
    for label, cell in cells.items():
        late = cell["late"]
        shown = []
        for name in names:
            x = late[name]
            if x is None:
                shown.append("-")
            elif name in ("q gap", "to correction"):
                shown.append(f"{x:.2f}")
            else:
                shown.append(f"{100 * x:.0f} %")
        lines.append(f"| {label} | {cell['seeds']} | " + " | ".join(shown) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--markdown", action="store_true", help="late in training, a table")
    args = parser.parse_args()
    cells = summarise(args.folder)
    if args.json:
        print(json.dumps(cells, indent=1))
        return
    if args.markdown:
        print(markdown(cells))
        return
    table = Table(title=f"{args.folder}: early / late in training, mean over seeds")
    table.add_column("agent/mode")
    table.add_column("seeds")
    for name in COLUMNS:
        table.add_column(name)
    table.add_column("late failures (summed)")

    def show(x):
        return "-" if x is None else f"{x:.3g}"

    for label, cell in cells.items():
        table.add_row(
            label,
            str(cell["seeds"]),
            *(f"{show(cell['early'][n])} / {show(cell['late'][n])}" for n in COLUMNS),
            "; ".join(f"{k} {v}" for k, v in cell["failures_late"].items()),
        )
    Console(width=240).print(table)


if __name__ == "__main__":
    main()
