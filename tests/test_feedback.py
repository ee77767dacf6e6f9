"""Feedback: per-row lists built in one pass, wire messages, and the Python API around them."""

import json

import numpy as np
import pytest
from conftest import HEADER, clock_model, condition

from cep_supervisor import Supervisor, compile_model, load_model
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.engine.feedback import _expand, distinct_rows
from cep_supervisor.service import documents as D

pytestmark = pytest.mark.usefixtures("backend")  # on both executors


@pytest.mark.parametrize("k", [1, 5, 62, 63, 130])
def test_per_row_lists_match_a_row_by_row_build(k):
    rng = np.random.default_rng(k)
    masks = [rng.random(50) < 0.3 for _ in range(k)]
    matrix = np.column_stack(masks)
    distinct, index = distinct_rows(matrix, lambda i: [j for j in range(k) if matrix[i, j]])
    assert _expand(distinct, index) == [[j for j in range(k) if masks[j][i]] for i in range(50)]
    assert len(distinct) == len({tuple(d) for d in distinct})  # each combination built once


@pytest.mark.parametrize("k", [0, 1, 7, 64, 65, 130])
@pytest.mark.parametrize("n", [0, 1, 2, 50])
def test_distinct_rows_of_a_matrix_match_a_row_by_row_build(n, k):
    masks = np.random.default_rng(n * 1000 + k).random((n, k)) < 0.2
    masks[n // 2 :] = masks[: n - n // 2]  # (rows that repeat others)
    distinct, index = distinct_rows(masks, lambda i: np.flatnonzero(masks[i]).tolist())
    assert index.shape == (n,)
    assert _expand(distinct, index) == [np.flatnonzero(row).tolist() for row in masks]
    assert len(distinct) == len({tuple(d) for d in distinct})  # each built once


def test_batch_lists_equal_the_per_row_views():
    names = ["cooperative-left", "collaborative-right", "switch-side", "wrong-way"]
    episodes = [hri_episode(names[i % 4], env=i, wait=10 + i) for i in range(24)]
    n = len(episodes)  # (a fleet: the lists of its rows are found together)
    sup = Supervisor(load_model("hri_disassembly"), n_envs=n)
    for k in range(min(map(len, episodes))):
        rows = [e[k]["fields"] for e in episodes]
        fb = sup.step(
            {n: np.array([r[n] for r in rows], dtype=float) for n in rows[0]}, step=[k] * n
        )
        assert fb.fired_lists() == [fb.fired(i) for i in range(n)]
        assert fb.active_lists() == [fb.active(i) for i in range(n)]
        for distinct, index in (fb.fired_table(), fb.active_table()):
            assert index.shape == (n,) and 0 <= index.min() and index.max() < len(distinct)
        json.dumps(D.feedback_map(fb, 0))  # plain Python types, ready for the wire
        assert D.feedback_maps(fb, [None] * n, list(range(n))) == [
            D.feedback_map(fb, i) for i in range(n)
        ]


def test_reset_forgets_an_environment():
    sup = Supervisor(
        compile_model(
            HEADER
            + clock_model(
                '[observations.O.properties]\nD = "x - first(x)"',
                condition("moved", "o.D > 0", reward=1, penalty=-1),
            )
        ),
        n_envs=2,
    )
    sup.step({"x": np.array([1.0, 1.0])}, step=[0, 0])
    assert sup.step({"x": np.array([2.0, 2.0])}, step=[1, 1]).reward.tolist() == [1, 1]
    sup.reset(env=[1])  # env 1 starts afresh: its first(x) is taken again
    assert sup.step({"x": np.array([3.0, 3.0])}, step=[2, 2]).reward.tolist() == [1, -1]


def test_a_python_observer_supplies_properties(tmp_path, monkeypatch):
    (tmp_path / "my_observers.py").write_text(
        "import numpy as np\n"
        "def speed(fields, n):\n"
        "    return {'Speed': np.abs(np.asarray(fields['v'], dtype=float))}\n"
        "speed.properties = ('Speed',)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    model = compile_model(
        HEADER
        + clock_model(
            '[observations.O]\nobserver = "my_observers:speed"',
            condition("fast", "o.Speed > 1", reward=1, penalty=-1),
        )
    )
    sup = Supervisor(model, n_envs=2, backend="auto")  # (the compiled executor cannot call it)
    assert sup.backend == "numpy" and "Python observer" in sup.backend_reason
    assert sup.step({"v": np.array([-3.0, 0.5])}, step=[0, 0]).reward.tolist() == [1, -1]


def test_a_missing_observer_is_a_model_error():
    from cep_supervisor import ModelError

    with pytest.raises(ModelError, match="cannot load observer 'no_such_module:f'"):
        compile_model(HEADER + clock_model('[observations.O]\nobserver = "no_such_module:f"'))


def test_replay_realtime_keeps_the_recorded_pace(tmp_path, monkeypatch):
    """With --realtime each sample waits for its recorded time (on a fake clock)."""
    import cep_supervisor.service.replay as replay_module

    msgs = hri_episode("collaborative-left")[:21]  # t from 0.0 to 0.2 s
    src = tmp_path / "in.jsonl"
    src.write_text("".join(json.dumps(m) + "\n" for m in msgs))
    clock = {"now": 100.0, "slept": []}
    monkeypatch.setattr(replay_module.time, "perf_counter", lambda: clock["now"])

    def sleep(seconds):
        clock["slept"].append(seconds)
        clock["now"] += seconds

    monkeypatch.setattr(replay_module.time, "sleep", sleep)
    stats = replay_module.replay(load_model("hri_disassembly"), src, realtime=True)
    assert stats.feedback == 21
    assert sum(clock["slept"]) == pytest.approx(0.2)
    assert len(clock["slept"]) == 20  # one wait before each sample after the first
