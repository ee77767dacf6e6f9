"""The benchmark scripts run end to end on small settings and print their rows as JSON: a
bench that no longer matches the code it measures fails here, not on the day its numbers are
wanted. What they measure is never checked (no timing in unit tests)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.mark.parametrize(
    "script, args, keys",
    [
        ("lockstep.py", ["--queries", "150"], {"bare queryable", "daemon parts", "loops"}),
        ("intake.py", ["--runs", "20"], None),
        ("engine.py", ["--ticks", "20", "--repeats", "1", "--sizes", "1", "64"], None),
    ],
)
def test_a_bench_runs_and_prints_its_rows_as_json(script, args, keys):
    out = subprocess.run(
        [sys.executable, str(BENCH / script), *args, "--json"],
        capture_output=True, text=True, timeout=600, cwd=BENCH.parent,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    rows = json.loads(out.stdout)
    assert isinstance(rows, dict) and rows
    if keys is not None:
        assert set(rows) == keys
