"""The compiled executor answers as the numpy one, tick by tick, by machine: random models and
random streams (tests/random_models.py), the reference model on its scripted episodes, ticks
that switch from one executor to the other; and which executor runs, and why.

Values agree exactly but for the trajectory features (fitted by another eigen-solver), which
agree to 1e-9 relative. Each random model compiles in a few seconds: the default runs a few,
`CEP_TEST_MODELS=50` runs more.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from random_models import random_model, random_stream

from cep_supervisor import Supervisor, compile_model, load_model
from cep_supervisor.adapters.sim.scripted import SCENARIOS, hri_episode
from cep_supervisor.service import documents as D

MODELS = int(os.environ.get("CEP_TEST_MODELS", "6"))


def close(a, b) -> bool:
    """Equal, floats to 1e-9 relative (NaN equal to NaN)."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (a != a and b != b) or abs(a - b) <= 1e-9 * max(abs(a), abs(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(close(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def answers(fb, rows: int) -> list:
    """Everything a tick answers: each row's feedback map and the events (as events, and as
    the columns the wire messages are made of: a tick of one row makes them its own way)."""
    events = [(e.env, e.kind, e.element, e.name, e.episode, e.step, e.t) for e in fb.events()]
    columns = list(zip(*fb.event_columns(), strict=True))
    return [D.feedback_map(fb, j) for j in range(rows)] + [events, columns]


def run_both(model, stream, n: int, switch: bool = False):
    """(numpy answers, compiled answers) tick by tick; with `switch`, the second supervisor
    alternates executors from tick to tick, its state going with them."""
    reference = Supervisor(model, n_envs=n, backend="numpy")
    compiled = Supervisor(model, n_envs=n, backend="compiled")
    for k, (rows, fields, step, episode, t, reset) in enumerate(stream):
        if switch:
            compiled.use("numpy" if k % 3 == 1 else "compiled")
        args = dict(step=step, episode=episode, t=t, reset=reset, env=rows)
        yield (
            k,
            answers(reference.step(fields, **args), len(rows)),
            answers(compiled.step(fields, **args), len(rows)),
        )


def random_streams(test):
    """`test(seed, n, ticks)` over MODELS random models and streams (the same every run)."""
    return settings(
        max_examples=MODELS,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow],
        derandomize=True,
    )(given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 6), ticks=st.integers(60, 150))(test))


@random_streams
def test_random_models_and_streams_get_the_same_answers(seed, n, ticks):
    """Random expressions over random fields, steps, situations, Allen and Duration
    constraints, modes, terminate, graded values, corrections (to 0 too), trajectories;
    streams with resets, new episodes, missing data, NaN and subsets of the environments."""
    rng = np.random.default_rng(seed)
    model = compile_model(random_model(rng))
    for k, expected, got in run_both(model, random_stream(rng, n, ticks), n):
        assert close(got, expected), (seed, k)


def test_random_models_with_shaping_get_the_same_answers():
    """Potentials of the model and of solutions, over properties that go unknown, with
    episodes that end by a verdict or a reset, executors taking turns: the same `shaping`
    and `reward` on both. A random solution's potential may never count (its solution never
    active), so that shaping does happen is asked of the models together, not of each."""
    shaped_models = 0
    for seed in range(2 * MODELS):
        rng = np.random.default_rng(seed)
        model = compile_model(random_model(rng, shaping=True))
        n, ticks = 1 + seed % 6, 60 + (37 * seed) % 90
        switch = seed % 2 == 1  # half the models alternate executors tick by tick
        shaped = 0
        for k, expected, got in run_both(model, random_stream(rng, n, ticks), n, switch=switch):
            assert close(got, expected), (seed, k)
            maps = expected[:-2]  # (the last two: the tick's events, and their columns)
            shaped += sum(1 for fb in maps if fb.get("shaping", 0.0) != 0.0)
        shaped_models += shaped > 0
    assert shaped_models >= MODELS, f"shaping happened in {shaped_models} of {2 * MODELS} models"


def test_the_reference_model_on_its_episodes_and_executors_taking_turns():
    """The HRI model on the scripted episodes of every scenario (with tracker noise), once on
    the compiled executor and once alternating executors tick by tick: the same answers as
    the numpy executor's."""
    model = load_model("hri_disassembly")
    episodes = [hri_episode(name, env=i, seed=i, noise=0.02) for i, name in enumerate(SCENARIOS)]
    stream = []
    for k in range(max(map(len, episodes))):
        rows = [i for i, e in enumerate(episodes) if k < len(e)]
        msgs = [episodes[i][k] for i in rows]
        fields = {
            f: np.array([m["fields"][f] for m in msgs], dtype=float) for f in msgs[0]["fields"]
        }
        steps = np.array([m["step"] for m in msgs], dtype=float)
        stream.append((np.array(rows), fields, steps, np.zeros(len(rows), np.int64), None, None))
    for switch in (False, True):
        fired = 0
        for k, expected, got in run_both(model, stream, len(episodes), switch):
            assert close(got, expected), (switch, k)
            fired += sum(bool(m["fired"]) for m in expected[:-2])
        assert fired > 300  # the episodes exercised the model


def test_which_executor_runs_and_why(monkeypatch):
    model = load_model("hri_disassembly")
    sup = Supervisor(model, backend="auto")
    assert sup.backend == "compiled" and sup.backend_reason
    again = Supervisor(model, backend="auto")
    assert again.backend_reason == "loaded from the cache"
    assert Supervisor(model, backend="numpy").backend == "numpy"
    monkeypatch.setenv("CEP_SUPERVISOR_BACKEND", "compiled")
    assert Supervisor(model).backend == "compiled"
    observed = compile_model(
        """
[model]
name = "observed"
[action]
names = ["u"]
[observations.O]
observer = "inplace_observer:centred"
[steps.S]
[situations.A]
[[solutions]]
situation = "A"
step = "S"
  [[solutions.conditions]]
  constraint = "o.Spread > 0"
  instances = { o = "O" }
  reward = 1
"""
    )
    fallback = Supervisor(observed, backend="auto")
    assert fallback.backend == "numpy" and "Python observer" in fallback.backend_reason
    with pytest.raises(ValueError, match="compiled executor cannot take model 'observed'"):
        Supervisor(observed, backend="compiled")
    with pytest.raises(ValueError, match="backend must be one of"):
        Supervisor(model, backend="fast")
    # without [fields], the kernel is specialised once the first tick has shown the shapes
    undeclared = compile_model(
        """
[model]
name = "undeclared"
[action]
names = ["u"]
[observations.O.properties]
Z = "tcp[2]"
[steps.S]
[situations.A]
[[solutions]]
situation = "A"
step = "S"
instances = { o = "O" }
  [[solutions.conditions]]
  constraint = "o.Z > 0.5"
  reward = 1
"""
    )
    waiting = Supervisor(undeclared, backend="compiled")
    assert waiting.backend_reason == "waits for the fields' shapes"
    fb = waiting.step({"tcp": np.array([[0.0, 0.0, 1.0]])}, step=[0])
    assert fb.reward.tolist() == [1.0] and waiting.backend_reason != "waits for the fields' shapes"


def test_a_kernel_is_cached_under_its_runtime_helpers_too():
    """A kernel's machine code holds the runtime helpers it calls (runtime.py): their source is
    part of its cache key, so a changed helper is never run from a kernel cached before."""
    import hashlib
    from pathlib import Path

    from cep_supervisor.engine.compiled import executor, runtime

    source = Path(runtime.__file__).read_bytes()
    assert f"runtime {hashlib.sha256(source).hexdigest()[:16]}" in executor._versions()


def test_check_names_the_executor(capsys, monkeypatch, tmp_path):
    from cep_supervisor.cli import main

    monkeypatch.setenv("CEP_SUPERVISOR_BACKEND", "auto")
    assert main(["check", "--compile", "hri_disassembly"]) == 0
    assert "executor: compiled" in capsys.readouterr().out
    monkeypatch.setenv("CEP_SUPERVISOR_CACHE", str(tmp_path))  # a cache that holds nothing
    assert main(["check", "hri_disassembly"]) == 0
    assert "not compiled yet" in capsys.readouterr().out
    assert main(["check", "--backend", "numpy", "hri_disassembly"]) == 0
    assert "executor: numpy" in capsys.readouterr().out
