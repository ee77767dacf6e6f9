"""bench/reproduce.py: the study's measures on curves with known answers, runs kept only under
their settings and the code's version, and the whole path (`--quick`) end to end."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def reproduce():
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "bench" / "reproduce.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["reproduce"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def seed(final, curve, every=1000):
    curve = np.asarray(curve, dtype=float)
    return {"final_success": final, "failures": {"cooperative: On time": 1},
            "steps": every * np.arange(1, len(curve) + 1), "success": curve}  # fmt: skip


def test_measure_b_is_the_first_step_the_smoothed_curve_reaches_the_level(reproduce):
    smooth = reproduce.smoothed(1000 * np.arange(1, 7), np.array([0, 0.3, 0.6, 0.9, 0.9, 0.9]), 3)
    assert list(smooth[0]) == [3000, 4000, 5000, 6000]
    np.testing.assert_allclose(smooth[1], [0.3, 0.6, 0.8, 0.9])
    assert reproduce.first_reaching(smooth, 0.6, budget=6000) == 4000  # reached exactly
    assert reproduce.first_reaching(smooth, 0.95, budget=6000) == 6000  # never: the budget
    assert reproduce.first_reaching(reproduce.smoothed(np.array([1]), np.array([1.0]), 3), 0.1,
                                    budget=9) == 9  # too short to smooth  # fmt: skip


def test_the_measures_against_the_baseline_with_their_intervals(reproduce):
    protocol = replace(reproduce.QUICK, agents=("sac",), modes=("evaluative", "corrective"),
                       budget={"sac": 6000}, bootstrap=500)  # fmt: skip
    slow = [0.0, 0.1, 0.2, 0.5, 0.8, 0.8]  # smoothed: 0.1, 0.27, 0.5, 0.7: 0.72 never
    base = [seed(0.8, slow), seed(0.8, [0, 0, 0.3, 0.8, 0.8, 0.8]), seed(0.8, slow)]
    fast = [seed(0.9, [0.6, 0.8, 0.8, 0.9, 0.9, 0.9]), seed(1.0, [0.8, 0.8, 0.8, 1, 1, 1]),
            seed(0.5, [0, 0, 0, 0, 0, 0])]  # fmt: skip
    rows = reproduce.measures({("sac", "evaluative"): base, ("sac", "corrective"): fast},
                              protocol)  # fmt: skip
    evaluative, corrective = rows["sac", "evaluative"], rows["sac", "corrective"]
    assert evaluative["target"] == pytest.approx(0.72)  # 90 % of the baseline's mean final
    # the baseline's seeds: smoothed [0.1, 0.27, 0.5, 0.7] never reach 0.72 (the budget, 6000);
    # the second [0.1, 0.37, 0.63, 0.8] reaches it at 6000 too
    assert evaluative["reached_each"] == [6000, 6000, 6000]
    assert corrective["reached_each"] == [3000, 3000, 6000]  # the last never: the budget
    assert corrective["speed_ratio"] == pytest.approx(0.5)
    assert evaluative["speed_ratio"] == 1.0
    assert corrective["final_mean"] == pytest.approx(0.8)
    low, high = corrective["final_ci"]
    assert 0.5 <= low <= 0.8 <= high <= 1.0
    assert corrective["speed_ci"][0] <= 0.5 <= corrective["speed_ci"][1]
    assert corrective["failures"] == {"cooperative: On time": 3}
    again = reproduce.measures({("sac", "evaluative"): base, ("sac", "corrective"): fast},
                               protocol)  # fmt: skip
    assert again["sac", "corrective"]["speed_ci"] == corrective["speed_ci"]  # seeded
    assert reproduce.goal_met(corrective, "corrective", protocol) == "not met"  # A under 90 %
    assert reproduce.goal_met(dict(corrective, final_mean=0.95), "corrective", protocol) == "met"


def test_a_run_is_kept_only_under_its_settings_and_the_codes_version(reproduce, tmp_path):
    protocol = reproduce.STUDY
    run = protocol.run("sac", "corrective", 0, tmp_path)
    key = reproduce.key_of(run, "abc", protocol)
    folder = Path(run.out)
    folder.mkdir(parents=True)
    (folder / "learning_curve.csv").write_text("step,eval_success\n2500,0.5\n")
    (folder / "result.json").write_text(json.dumps({"key": key, "final_success": 0.5}))
    assert reproduce.kept_result(folder.name, key, [tmp_path])["final_success"] == 0.5
    assert reproduce.kept_result(folder.name, reproduce.key_of(run, "abd", protocol),
                                 [tmp_path]) is None  # other code  # fmt: skip
    other = reproduce.key_of(replace(run, steps=30_000), "abc", protocol)
    assert reproduce.kept_result(folder.name, other, [tmp_path]) is None  # other settings
    fewer = reproduce.key_of(run, "abc", replace(protocol, final_episodes=100))
    assert reproduce.kept_result(folder.name, fewer, [tmp_path]) is None  # evaluated otherwise
    # where it was written from and by which executor do not change what a run does
    elsewhere = replace(run, out=str(tmp_path / "x"), workdir="/elsewhere", backend="numpy")
    assert reproduce.key_of(elsewhere, "abc", protocol) == key
    # a report from kept runs takes them whatever code made them, with the protocol's settings
    assert reproduce.kept_any(("sac", "corrective", 0), folder, protocol) is not None
    assert reproduce.kept_any(("sac", "corrective", 0), folder, reproduce.QUICK) is None


def test_the_codes_version_is_what_the_code_does(reproduce, tmp_path):
    """The same code gives the same fingerprint; another mode's probe another; and it is made
    once per source tree."""
    first = reproduce.behaviour("ppo", "evaluative")
    assert reproduce.behaviour("ppo", "evaluative") == first
    assert reproduce.behaviour("ppo", "corrective") != first
    console = reproduce.Console(quiet=True)
    cache = tmp_path / "versions.json"
    versions = reproduce.code_versions([("ppo", "evaluative")], cache, console)
    assert versions == {("ppo", "evaluative"): first}
    kept = json.loads(cache.read_text())
    kept[reproduce.source_hash()]["ppo/evaluative"] = "made before"
    cache.write_text(json.dumps(kept))
    assert reproduce.code_versions([("ppo", "evaluative")], cache, console) == {
        ("ppo", "evaluative"): "made before"
    }


def run_quick(command: list[str]) -> subprocess.CompletedProcess:
    """The command in a process group of its own, so that a timeout takes its training
    workers down with it."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, start_new_session=True)  # fmt: skip
    try:
        out, err = process.communicate(timeout=1200)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        raise
    return subprocess.CompletedProcess(command, process.returncode, out, err)


def test_quick_runs_the_whole_path_and_goes_on_where_it_stopped(tmp_path):
    command = [sys.executable, str(ROOT / "bench" / "reproduce.py"), "--quick", "--out",
               str(tmp_path)]  # fmt: skip
    first = run_quick(command)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "0 runs kept, 8 to train" in first.stdout
    record = tmp_path / "record"
    summary = json.loads((record / "summary.json").read_text())
    assert len(summary["rows"]) == 4 and summary["protocol"]["seeds"] == 2
    assert (record / "curves.png").stat().st_size > 10_000
    assert "| SAC | corrective |" in (record / "table.md").read_text()
    assert len(list((record / "runs").glob("*/result.json"))) == 8
    again = run_quick(command)
    assert again.returncode == 0 and "8 runs kept, 0 to train" in again.stdout
    report = run_quick([*command, "--report"])
    assert (
        report.returncode == 0
        and json.loads((record / "summary.json").read_text())["rows"] == (summary["rows"])
    )
