"""Shared helpers: build small models and drive the engine tick by tick."""

from __future__ import annotations

import numpy as np
import pytest

from cep_supervisor import Supervisor, compile_model

HEADER = """
[model]
name = "test"
dt = 0.1

[action]
names = ["u", "w"]
low = [-1.0, -1.0]
high = [1.0, 1.0]
"""


class Driver:
    """Feeds one environment scalar fields tick by tick and keeps every feedback."""

    def __init__(self, body: str, n_envs: int = 1):
        self.model = compile_model(HEADER + body)
        self.sup = Supervisor(self.model, n_envs=n_envs)
        self.step_no = 0
        self.episode = 0
        self.log = []

    def tick(self, t=None, reset=False, episode=None, **fields):
        if episode is not None and episode != self.episode:
            self.episode = episode
            self.step_no = 0
        arrays = {k: np.array([np.nan if v is None else v], dtype=float) for k, v in fields.items()}
        fb = self.sup.step(
            arrays,
            step=[self.step_no],
            episode=[self.episode],
            t=None if t is None else [t],
            reset=[reset],
        )
        self.step_no += 1
        self.log.append(fb)
        return fb

    @staticmethod
    def names(fb) -> list[str]:
        return [f["condition"] for f in fb.fired(0)]


@pytest.fixture
def driver():
    return Driver
