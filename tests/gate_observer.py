"""A Python observer that holds its tick while the test wants (tests/test_faults.py): a state
whose field `v` is GATE holds the daemon's engine until the file named by $CEP_TEST_GATE
exists, and says it holds by making that name + ".held". So a test knows, without waiting on
the clock, that the daemon is busy while it stops it, and lets it go on when it chooses."""

import os
import time
from pathlib import Path

import numpy as np

GATE = 7.0  # the value of `v` that holds the tick


def held(fields, n):
    v = np.asarray(fields["v"], dtype=np.float64).reshape(n, -1)[:, 0]
    gate = os.environ.get("CEP_TEST_GATE")
    if gate and (v == GATE).any():
        Path(gate + ".held").touch()
        while not os.path.exists(gate):
            time.sleep(0.005)
    return {"X": v}


held.properties = ("X",)
