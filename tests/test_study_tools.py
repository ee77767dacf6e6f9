"""bench/diagnose.py and bench/corrections.py, the diagnosis's tools (docs/results.md)."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def write_curve(folder: Path, rows: list[dict]) -> None:
    folder.mkdir(parents=True)
    with open(folder / "learning_curve.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_diagnose_averages_the_seeds_early_and_late(tmp_path):
    diagnose = script("diagnose")
    for seed, late in ((0, 0.6), (1, 0.8)):
        rows = [
            {
                "step": 1000 * (k + 1),
                "eval_success": v,
                "eval_corrected_success": "",
                "corrected_share": 0.1,
                "offered_share": 0.2,
                "eval_offered": 0.1,
                "eval_hint_agree": 0.5,
                "loss": f"q_gap={-k};to_correction=1.5",
                "eval_failures": "cooperative: On time=2",
            }
            for k, v in enumerate((0.0, 0.3, late))
        ]
        write_curve(tmp_path / f"sac-corrective-imitation-{seed}", rows)
    cells = diagnose.summarise(tmp_path)
    cell = cells["sac/corrective-imitation"]
    assert cell["seeds"] == 2
    assert cell["early"]["eval alone"] == 0.0 and cell["late"]["eval alone"] == pytest.approx(0.7)
    assert cell["late"]["q gap"] == -2.0 and cell["late"]["eval corrected"] is None
    assert cell["failures_late"] == {"cooperative: On time": 4}
    table = diagnose.markdown(cells)
    assert "| sac/corrective-imitation | 2 | 70 % | - | 10 % |" in table


def test_the_corrections_carry_an_episode_only_when_held():
    """A policy that does nothing never succeeds, corrections executed as given or not; held,
    they move the robot (a few episodes: the table's numbers come from the bench)."""
    corrections = script("corrections")
    nothing = corrections.policies(np.random.default_rng(0))["does nothing"]
    given = corrections.play(nothing, hold=1, episodes=8)
    assert given["success"] == 0.0 and 0.0 < given["corrected_share"] < 0.1
    held = corrections.play(nothing, hold=10, episodes=8)
    assert held["corrected_share"] > 3 * given["corrected_share"]
    assert corrections.play(nothing, hold=0, episodes=8)["corrected_share"] == 0.0
