"""Shared helpers: build small models and drive the engine tick by tick.

The engine's executor is the numpy one unless a test asks for another: the `driver` fixture
runs each engine test on both executors (each small model compiles in a few seconds, once per
machine: kernels are cached by their hash).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from cep_supervisor import Supervisor, compile_model

# every Supervisor a test (or a daemon it starts) makes, unless it names its executor
os.environ.setdefault("CEP_SUPERVISOR_BACKEND", "numpy")


def _keep_dds_on_loopback() -> None:
    """Every ROS 2 process of the tests (rclpy here, the nodes they start) keeps DDS on this
    machine: discovery on localhost only and the loopback-only Fast DDS profile, set before
    rclpy starts; a ROS domain of this test process's own, so that parallel workers (and
    other test runs on the machine) do not see each other's topics."""
    from cep_supervisor.adapters.ros2.dds import use_loopback

    use_loopback(domain_id=1 + os.getpid() % 100)


_keep_dds_on_loopback()

HEADER = """
[model]
name = "test"
dt = 0.1

[action]
names = ["u", "w"]
low = [-1.0, -1.0]
high = [1.0, 1.0]
"""


def condition(name: str, constraint: str, **fields) -> str:
    """A [[solutions.conditions]] table: reward=1, penalty=-1, mode="once", ..."""
    extra = "".join(
        f"  {k} = {v}\n" if isinstance(v, int | float) else f'  {k} = "{v}"\n'
        for k, v in fields.items()
    )
    return f"""
  [[solutions.conditions]]
  name = "{name}"
  constraint = "{constraint}"
{extra}"""


def clock_model(observations: str, *conditions: str, instances: str = '{ o = "O" }') -> str:
    """A model with one solution that is always active (situation Always, step Clock)."""
    return f"""
{observations}

[steps.Clock]

[situations.Always]

[[solutions]]
situation = "Always"
step = "Clock"
instances = {instances}
""" + "".join(conditions)


TWO_STEPS = """
[observations.O.properties]
A = "a"
B = "b"

[steps.SA]
instances = { o = "O" }
general = "o.A == 1"

[steps.SB]
instances = { o = "O" }
general = "o.B == 1"

[steps.Clock]

[situations.Always]

[[solutions]]
situation = "Always"
step = "SA"

[[solutions]]
situation = "Always"
step = "SB"

[[solutions]]
situation = "Always"
step = "Clock"
instances = { x = "STEPS::SA", y = "STEPS::SB" }
"""
"""Steps SA and SB active where fields a and b are 1; conditions see them as x and y."""


GATED = """
[observations.O.properties]
P = "p"
G = "g"

[steps.S]
instances = { o = "O" }
general = "o.P >= 0"

[situations.Go]
instances = { o = "O" }
general = "o.G == 1"
"""
"""Step S (while p >= 0) in situation Go (while g == 1): a situation that can start alone."""


class Driver:
    """Feeds one environment scalar fields tick by tick and keeps every feedback."""

    backend = "numpy"

    def __init__(self, body: str, n_envs: int = 1):
        self.model = compile_model(HEADER + body)
        self.sup = Supervisor(self.model, n_envs=n_envs, backend=self.backend)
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


class CompiledDriver(Driver):
    backend = "compiled"


@pytest.fixture(params=["numpy", "compiled"])
def backend(request, monkeypatch):
    """Every Supervisor the test makes without naming an executor runs on each of them (a
    module opts in with `pytestmark = pytest.mark.usefixtures("backend")`)."""
    monkeypatch.setenv("CEP_SUPERVISOR_BACKEND", request.param)
    return request.param


@pytest.fixture(params=["numpy", "compiled"])
def driver(request):
    """The Driver class, on each executor."""
    return Driver if request.param == "numpy" else CompiledDriver


def admit(session, entries) -> list:
    """The session's Result of each state: `entries` are maps (checked as JSON Lines are) or
    (key env, map or msgpack bytes) pairs (as the daemon takes them)."""
    from cep_supervisor.service.intake import decode_states

    pairs = [e if isinstance(e, tuple) else (None, e) for e in entries]
    return session.admit(decode_states(pairs)).results


def admit_batch(session, msg, group: str = "g", packed: bool = False):
    """(the batch's feedback map or None, its rows' errors and warnings, its events), as the
    daemon makes them of one batch message (a map, msgpack bytes, or its Columns)."""
    from cep_supervisor.service.intake import Columns, decode_batch

    answer = session.admit(msg if isinstance(msg, Columns) else decode_batch(msg, group))
    return answer.batch_message(packed), answer.reported(), answer.batch_events()
