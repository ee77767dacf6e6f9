"""Potential-based shaping (docs/language.md, "Shaping"): each tick's reward gains
`gamma * Phi(now) - Phi(previous tick)`, on both executors, through the documents and the
training path; a bad `shaping` or `gamma` is an error at its line and column."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cep_supervisor import ModelError, Supervisor, compile_model
from cep_supervisor.service import documents as D
from cep_supervisor.service import protocol as P

MODEL = """[model]
name = "shaped"
gamma = 0.5
instances = { a = "Arm" }
shaping = "-a.Distance"

[action]
names = ["u"]

[observations.Arm.properties]
Distance = "distance"
Holding = "holding"

[steps.Reach]
instances = { a = "Arm" }
general = "a.Distance > 1"

[steps.Hold]
instances = { a = "Arm" }
general = "a.Distance <= 1"

[situations.Always]

[[solutions]]
situation = "Always"
step = "Reach"

[[solutions]]
situation = "Always"
step = "Hold"
instances = { a = "Arm" }
shaping = "10 * a.Holding"

  [[solutions.conditions]]
  name = "held"
  constraint = "a.Holding >= 3"
  reward = 1
  terminate = "success"
"""

# (episode, distance, holding) per tick, and the shaping each must give with gamma 0.5:
# the model's potential -distance, Hold's 10 * holding while Hold is active
TICKS = [
    (0, 4.0, 0.0, 0.0),  # an episode's first tick: 0
    (0, 2.0, 0.0, 3.0),  # 0.5 * -2 - -4
    (0, math.nan, 0.0, 0.0),  # the model's potential missing: 0, and -2 kept
    (0, 1.0, 1.0, 6.5),  # 0.5 * -1 - -2, and Hold starts: 0.5 * 10 - 0
    (0, 0.5, 2.0, 0.75),  # 0.5 * -0.5 - -1, and 0.5 * 20 - 10
    (0, 2.0, 2.0, -20.5),  # 0.5 * -2 - -0.5, and Hold ended: 0 - 20
    (0, 1.0, 3.0, 2.0),  # held: the episode ends, every Phi(now) counts as 0: 0 - -2, 0 - 0
    (1, 3.0, 0.0, 0.0),  # a new episode: 0
    (1, 2.0, 0.0, 2.0),  # 0.5 * -2 - -3
]


def _run(backend: str, text: str = MODEL):
    sup = Supervisor(compile_model(text), n_envs=1, backend=backend)
    step = {0: 0, 1: 0}
    out = []
    for episode, distance, holding, _ in TICKS:
        fields = {"distance": np.array([distance]), "holding": np.array([holding])}
        fb = sup.step(fields, step=[step[episode]], episode=[episode])
        step[episode] += 1
        out.append((fb, D.feedback_map(fb, 0, seq=len(out), env=0)))
    return out


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_shaping_tick_by_tick(backend):
    """The first tick, a missing potential, a solution entering and leaving, a verdict and a
    new episode: the shaping of each tick, the reward (consolidated value plus shaping) and
    has_reward (a value fired, or shaping)."""
    for k, ((fb, doc), (_, _, _, want)) in enumerate(zip(_run(backend), TICKS, strict=True)):
        fired = 1.0 if k == 6 else 0.0
        assert doc["shaping"] == want, k
        assert doc["reward"] == fired + want, k
        assert doc["has_reward"] == (fired != 0 or want != 0), k
        assert fb.shaping[0] == want and fb.reward[0] == fired + want
    assert _run(backend)[6][1]["terminate"] == "success"


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_shaping_travels_beside_reward_only_where_the_model_has_it(backend):
    """The key follows `reward` in the feedback map, the batch map and what an agent reads
    (FeedbackColumns); a model without a potential answers without it."""
    fb, doc = _run(backend)[1]
    assert list(doc)[5:8] == ["reward", "shaping", "has_reward"]
    batch = P.unpack(P.pack_map(D.batch_map([(fb, [0], [1])], "g", True, True)))
    assert D.batch_rows(batch)[0] == doc
    assert D.FeedbackColumns(batch=batch).shaping.tolist() == [3.0]
    assert D.FeedbackColumns(messages=[doc]).shaping.tolist() == [3.0]
    plain = MODEL.replace('shaping = "-a.Distance"\n', "").replace(
        'shaping = "10 * a.Holding"\n', ""
    )
    fb, doc = _run(backend, plain)[1]
    assert fb.shaping is None and "shaping" not in doc
    assert doc["reward"] == 0.0 and doc["has_reward"] is False
    batch = P.unpack(P.pack_map(D.batch_map([(fb, [0], [1])], "g", True, True)))
    assert "shaping" not in batch and D.FeedbackColumns(batch=batch).shaping is None


def test_the_return_telescopes_to_minus_the_first_potential():
    """Over an episode that a verdict ends, the discounted sum of the shaping is -Phi(s0)
    whatever the path (Ng, Harada and Russell 1999): what leaves the optimal policy alone."""
    rng = np.random.default_rng(5)
    text = MODEL.replace("gamma = 0.5", "gamma = 0.9")
    for _ in range(3):
        sup = Supervisor(compile_model(text), n_envs=1, backend="numpy")
        distance = rng.uniform(0.5, 3.0, 12)  # Hold (and its potential) comes and goes
        distance[0] = 2.0
        holding = np.minimum(np.arange(12.0), 3.0) * (rng.random(12) < 0.5)
        distance[-1], holding[-1] = 1.0, 3.0  # held at the end: a verdict
        total = 0.0
        for k in range(12):
            fields = {"distance": distance[k : k + 1], "holding": holding[k : k + 1]}
            fb = sup.step(fields, step=[k], episode=[0])
            if not fb.terminate[0]:
                assert k < 11 and holding[k] < 3 or distance[k] > 1
            total += 0.9 ** (k - 1) * fb.shaping[0] if k else fb.shaping[0]
        assert fb.terminate[0] == 1
        assert total == pytest.approx(2.0, abs=1e-12)  # -Phi(s0): Reach, 2 from the target


def _error(old: str, new: str):
    """The first error of the model with `old` replaced (a gamma left out: one error per
    potential without one)."""
    with pytest.raises(ModelError) as exc:
        compile_model(MODEL.replace(old, new, 1), source="m.toml")
    return exc.value.diagnostics[0]


@pytest.mark.parametrize(
    "old, new, line, column, words",
    [
        ("gamma = 0.5", "gamma = 1.5", 3, 9, "a number in (0, 1], got 1.5"),
        ("gamma = 0.5", "gamma = 0", 3, 9, "a number in (0, 1], got 0"),
        ("gamma = 0.5", 'gamma = "0.9"', 3, 9, "a number in (0, 1], got '0.9'"),
        ('shaping = "-a.Distance"', 'shaping = "-a.Distanse"', 5, 13, "unknown property"),
        ('shaping = "-a.Distance"', 'shaping = "-a.Distance +"', 5, 25, "syntax error"),
        ('shaping = "-a.Distance"', "shaping = -1", 5, 11, "an expression string"),
        ('shaping = "10 * a.Holding"', 'shaping = "a.Holding > 1"', 32, 12, "expected a value"),
        ("gamma = 0.5\n", "", 4, 11, "needs the discount it assumes"),
        ('step = "Hold"\n', 'step = "Hold"\ngamma = 0.9\n', 31, 9, "differs from the 0.5"),
        ('step = "Reach"\n', 'step = "Reach"\ngamma = 0.5\n', 27, 9, "belongs with a shaping"),
    ],
)
def test_bad_shaping_or_gamma_is_placed(old, new, line, column, words):
    diag = _error(old, new)
    assert words in diag.message, diag.message
    assert (diag.file, diag.line, diag.column) == ("m.toml", line, column), str(diag)


def test_check_names_the_potentials(tmp_path, capsys):
    from cep_supervisor.cli import main

    path = tmp_path / "shaped.toml"
    path.write_text(MODEL)
    assert main(["check", str(path), "--backend", "numpy"]) == 0
    assert "shaping: potentials of the model, Always/Hold; gamma 0.5" in capsys.readouterr().out
