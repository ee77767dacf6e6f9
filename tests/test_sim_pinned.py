"""The simulation pinned to recorded numbers: seeded episodes of every scenario (the reach, a
feed with every fault, the feed without its self-filter, autoresets of the vector env) run
with the scripted expert, and every tick's observation, sample fields, feedback and feed
state compared with what the simulation gave when this file's data were recorded
(tests/data/sim_pinned.npz). A change to what the simulation computes fails here; a change
to how fast it computes it must not.

Each tick is kept as a digest: per row and per array a weighted sum (fixed pseudo-random
weights), NaN counted apart, compared to 1e-9; the last tick of each run in
full. Regenerate (only for an intended change of behaviour):
`python tests/test_sim_pinned.py --record`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from cep_supervisor.adapters.camera_skeleton.feed import FaultConfig
from cep_supervisor.adapters.sim.controllers import ScriptedExpert
from cep_supervisor.adapters.sim.env import HriDisassemblyVectorEnv, Supervised
from cep_supervisor.adapters.sim.task import TaskConfig
from cep_supervisor.adapters.sim.worker import REACH_IN, SCENARIOS

DATA = Path(__file__).parent / "data" / "sim_pinned.npz"
STEPS = 160
N = 2
FAULTY = FaultConfig(
    camera_hz=50.0, latency=1, drop=0.05, low_confidence=0.05,
    misidentify=0.05, phantom=0.05, swap=0.05,
)  # fmt: skip
# name: (scenario, task config)
RUNS = {name: (name, TaskConfig()) for name in SCENARIOS}
RUNS["reach-in"] = (REACH_IN, TaskConfig())
RUNS["faulty-feed"] = (None, TaskConfig(skeleton=FaultConfig(misidentify=0.1, phantom=0.05)))
RUNS["faulty-feed-reach"] = (REACH_IN, TaskConfig(skeleton=FAULTY))
RUNS["unfiltered"] = ("switch-side", TaskConfig(skeleton=FAULTY, self_filter=None))
RUNS["ground-truth"] = ("switch-mode", TaskConfig(skeleton=None))
REACH = 11  # where a tick's digests hold the worker's reach
VECTOR = "vector-autoreset"  # the vector env, drawn scenarios, episodes of 30 ticks


def _weights(size: int) -> np.ndarray:
    return np.random.default_rng(12345).uniform(0.5, 1.5, size)


def digest(x) -> np.ndarray:
    """(rows, 2): per row, a weighted sum and the NaN count of `x` (rows, ...)."""
    x = np.asarray(x, dtype=np.float64)
    x = x.reshape(len(x), -1)
    nan = np.isnan(x)
    clean = np.where(nan, 0.0, x)
    return np.stack([clean @ _weights(x.shape[1]), nan.sum(axis=1)], axis=1)


def _tick(task, fb, obs, feed) -> list[np.ndarray]:
    arrays = [obs, *task.fields().values(), task.worker.keypoints, task.physics.tcp_true]
    arrays.append(task.worker.reach)  # index REACH
    arrays += [fb.reward, fb.has_reward, fb.terminate, fb.hint, fb.correction, fb.corrected]
    if feed is not None:
        arrays += [feed.confidence, feed.misidentified, feed.filtered, feed.frames]
    return [digest(a) for a in arrays]


def _final(task, obs) -> np.ndarray:
    kp = task.keypoints.reshape(task.n, -1)
    return np.concatenate(
        [obs, kp, task.worker.keypoints.reshape(task.n, -1), task.physics.force], axis=1
    ).astype(np.float64)


def _stats(feed) -> np.ndarray:
    if feed is None or feed.self_filter is None:
        return np.zeros(9)
    s = feed.filter_stats
    c = feed.self_filter.counters
    return np.array(
        [s["keypoints"], s["misplaced"], s["misplaced_removed"], s["worker_removed"],
         *s["caught_by"].values(), c["keypoints_removed"]], dtype=np.float64,
    )  # fmt: skip


def run(name: str) -> dict[str, np.ndarray]:
    """The digests of one run: `ticks` (STEPS + 1, arrays, N, 2), `final`, `stats`."""
    if name == VECTOR:
        return _run_vector()
    scenario, config = RUNS[name]
    core = Supervised(N, config=config, backend="numpy")
    rng = np.random.default_rng(sum(map(ord, name)))
    fb = core.reset(np.arange(N), rng, scenario)
    task, feed = core.task, core.task.skeleton_feed
    expert = ScriptedExpert(task.physics.start)
    obs = task.observation()
    ticks = [_tick(task, fb, obs, feed)]
    for _ in range(STEPS):
        _, _, fb = core.step(expert(obs))
        obs = task.observation()
        ticks.append(_tick(task, fb, obs, feed))
    core.close()
    return {"ticks": np.array(ticks), "final": _final(task, obs), "stats": _stats(feed)}


def _run_vector() -> dict[str, np.ndarray]:
    env = HriDisassemblyVectorEnv(3, config=TaskConfig(max_steps=30), backend="numpy")
    obs, _ = env.reset(seed=3)
    expert = ScriptedExpert(env.task.physics.start)
    ticks = []
    for _ in range(STEPS):
        obs, reward, terminated, truncated, info = env.step(expert(obs))
        expert.tcp_start = env.task.physics.start.copy()
        arrays = [obs, reward, terminated, truncated, info["hint"], info["correction"],
                  info["step"], *env.task.fields().values()]  # fmt: skip
        ticks.append([digest(a) for a in arrays])
    env.close()
    task = env.task
    return {
        "ticks": np.array(ticks),
        "final": _final(task, obs),
        "stats": _stats(task.skeleton_feed),
    }


NAMES = [*RUNS, VECTOR]


@pytest.fixture(scope="module")
def recorded():
    with np.load(DATA) as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("name", NAMES)
def test_the_simulation_computes_what_it_computed_when_pinned(name, recorded):
    got = run(name)
    for part, value in got.items():
        want = recorded[f"{name}/{part}"]
        assert value.shape == want.shape, f"{name}/{part}: shape {value.shape} != {want.shape}"
        np.testing.assert_allclose(value, want, rtol=0, atol=1e-9, err_msg=f"{name}/{part}")


def test_the_pinned_runs_cover_what_they_should(recorded):
    # the faulty feeds put keypoints on the robot and the filter removes some; the reaches
    # begin within the run; the vector run resets its episodes
    assert recorded["faulty-feed/stats"][1] > 0 and recorded["faulty-feed/stats"][2] > 0
    assert recorded["faulty-feed-reach/stats"][1] > 0
    for name in ("reach-in", "faulty-feed-reach"):
        assert (recorded[f"{name}/ticks"][-1, REACH, :, 0] > 0).any()  # worker.reach
    steps = recorded[f"{VECTOR}/ticks"][:, 6, :, 0]  # info["step"] per tick and row
    assert (np.diff(steps, axis=0) < 0).any()


if __name__ == "__main__" and "--record" in sys.argv:
    DATA.parent.mkdir(exist_ok=True)
    out = {f"{name}/{part}": v for name in NAMES for part, v in run(name).items()}
    np.savez_compressed(DATA, **out)
    print(f"wrote {DATA} ({DATA.stat().st_size} bytes)")
