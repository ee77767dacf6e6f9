"""The Gymnasium environments with the supervisor in the loop."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from zenoh_helpers import client, daemon

import cep_supervisor.adapters.sim  # noqa: F401  (registers the environment)
from cep_supervisor import Supervisor, load_model
from cep_supervisor.adapters.sim import ENV_ID
from cep_supervisor.adapters.sim.agent import run_episodes
from cep_supervisor.adapters.sim.controllers import ScriptedExpert
from cep_supervisor.adapters.sim.env import HriDisassemblyEnv, HriDisassemblyVectorEnv
from cep_supervisor.adapters.sim.supervision import ZenohSupervisor, state_message
from cep_supervisor.adapters.sim.task import OBS
from cep_supervisor.adapters.sim.worker import SCENARIOS
from cep_supervisor.service import protocol as P

MODEL = load_model("hri_disassembly")


def expert_episode(env: HriDisassemblyEnv, seed: int, scenario=None):
    """Run the expert for a whole episode: (observations, rewards, infos)."""
    obs, info = env.reset(seed=seed, options={"scenario": scenario})
    expert = ScriptedExpert(env.task.physics.start[0])
    observations, rewards, infos = [obs], [], [info]
    while True:
        obs, reward, terminated, truncated, info = env.step(expert(obs)[0])
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            return np.array(observations), np.array(rewards), infos


def test_check_env_passes():
    env = gym.make(ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()
    check_env(HriDisassemblyEnv(corrective=True), skip_render_check=True)


def test_make_vec_builds_the_batched_environment():
    envs = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, HriDisassemblyVectorEnv)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (3, 65) and envs.action_space.shape == (3, 2)
    envs.close()


def test_same_seed_same_episode():
    a = expert_episode(HriDisassemblyEnv(), seed=7)
    b = expert_episode(HriDisassemblyEnv(), seed=7)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = expert_episode(HriDisassemblyEnv(), seed=8)
    assert len(c[1]) != len(a[1]) or not np.array_equal(c[0][: len(a[0])], a[0][: len(c[0])])


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_the_expert_solves_every_scenario(scenario):
    for seed in range(3):
        _, rewards, infos = expert_episode(HriDisassemblyEnv(), seed, scenario)
        assert infos[-1]["verdict"] == "success", (scenario, seed)
        fired = {f["condition"] for info in infos for f in info["fired"]}
        assert "Static" in fired  # it waited while the worker was behind the robot
        # cooperative episodes end at the cube; collaborative ones (a switch-mode episode
        # becomes one) when the worker takes the part
        if scenario.startswith("cooperative") or scenario == "switch-side":
            assert {"Correct disassembly", "Reached"} <= fired
        else:
            assert "Correct disassembly" in fired and "Reached" not in fired


def test_expert_succeeds_in_99_percent_and_random_in_under_5_percent_of_200_episodes():
    expert = run_episodes(HriDisassemblyVectorEnv(8), "expert", 200, seed=11)
    random = run_episodes(HriDisassemblyVectorEnv(8), "random", 200, seed=11)
    assert len(expert.episodes) == len(random.episodes) == 200
    assert expert.rate() >= 0.99
    assert random.rate() < 0.05
    # the draws cover every kind of episode
    kinds = {e.scenario for e in expert.episodes}
    assert any("switch-side" in k for k in kinds) and any("switch-mode" in k for k in kinds)
    assert {k.split("+")[0] for k in kinds} == {
        "cooperative-left",
        "cooperative-right",
        "collaborative-left",
        "collaborative-right",
    }


def test_the_observation_is_paper_eq_12_of_the_sample_fields():
    env = HriDisassemblyEnv()
    obs, _ = env.reset(seed=1, options={"scenario": "cooperative-right"})
    expert = ScriptedExpert(env.task.physics.start[0])
    for _ in range(150):
        obs, *_ = env.step(expert(obs)[0])
    f = {k: v[0] for k, v in env.task.fields().items()}
    start = env.task.physics.start[0]
    np.testing.assert_allclose(obs[OBS["tcp"]], f["tcp"] - start, atol=1e-6)
    np.testing.assert_allclose(obs[OBS["tcp_prev"]], f["tcp_prev"] - start, atol=1e-6)
    np.testing.assert_allclose(obs[OBS["force"]], f["force"], atol=1e-5)
    np.testing.assert_allclose(
        obs[OBS["keypoints"]].reshape(17, 3), f["keypoints"] - f["tcp"], atol=1e-6
    )
    np.testing.assert_allclose(obs[OBS["target"]], f["target"] - f["tcp"][:2], atol=1e-6)
    np.testing.assert_allclose(obs[OBS["target"]] + f["tcp"][:2], [0.55, 0.25], atol=1e-6)
    assert obs[OBS["t_ep"]][0] == pytest.approx(150 / 1000)
    assert obs[OBS["progress"]][0] == pytest.approx(f["progress"])
    assert obs[OBS["hri_mode"]][0] == 0.0
    assert env.observation_space.contains(obs)


def test_the_worker_starts_behind_then_takes_a_side_and_may_switch():
    env = HriDisassemblyEnv()
    obs, _ = env.reset(seed=2, options={"scenario": "switch-side"})
    w = env.task.worker
    expert = ScriptedExpert(env.task.physics.start[0])
    nearest_side = []
    while True:
        kp, tcp = env.task.keypoints[0], env.task.physics.tcp[0]
        nearest = kp[np.argmin(np.linalg.norm(kp - tcp, axis=1))]
        if env.task.step_count[0] < w.choose_tick[0]:
            assert nearest[0] < 0  # behind the robot
        elif nearest[0] > 0:
            nearest_side.append(np.sign(nearest[1]))
        obs, _, terminated, truncated, info = env.step(expert(obs)[0])
        if terminated or truncated:
            break
    assert info["verdict"] == "success"
    # left first, then right: one change of side, during the extraction
    changes = np.flatnonzero(np.diff(nearest_side))
    assert nearest_side[0] == 1 and nearest_side[-1] == -1 and len(changes) >= 1

    obs, _ = env.reset(seed=2, options={"scenario": "switch-mode"})
    modes = set()
    while True:
        obs, _, terminated, truncated, info = env.step(expert(obs)[0])
        modes.add(float(env.task.worker.mode[0]))
        if terminated or truncated:
            break
    assert modes == {0.0, 1.0} and info["verdict"] == "success"


def test_the_vector_env_is_one_batch_that_equals_each_env_judged_alone():
    n = 4
    envs = HriDisassemblyVectorEnv(n)
    obs, _ = envs.reset(seed=5)
    expert = ScriptedExpert(envs.task.physics.start)
    alone = [Supervisor(MODEL) for _ in range(n)]
    first = {k: v.copy() for k, v in envs.task.fields().items()}
    for i, sup in enumerate(alone):
        sup.step({k: v[i : i + 1] for k, v in first.items()}, [0], [0], reset=[True])
    episodes = np.zeros(n, dtype=int)
    for _ in range(400):
        before = envs.task.step_count.copy()
        obs, reward, terminated, truncated, info = envs.step(expert(obs))
        done = terminated | truncated
        fields = envs.task.fields()
        for i, sup in enumerate(alone):
            if done[i]:
                continue  # reset in the same step: its last sample is gone from the task
            fb = sup.step(
                {k: v[i : i + 1] for k, v in fields.items()},
                [before[i] + 1],
                [episodes[i]],
            )
            assert fb.reward[0] == reward[i]
            np.testing.assert_array_equal(fb.hint[0], info["hint"][i])
        for i in np.flatnonzero(done):
            episodes[i] += 1
            alone[i].step(
                {k: v[i : i + 1] for k, v in fields.items()}, [0], [episodes[i]], reset=[True]
            )
    assert episodes.sum() >= n  # the batch went through resets


def test_corrective_feedback_is_executed_only_when_asked():
    def wrong_way(corrective: bool):
        env = HriDisassemblyEnv(corrective=corrective)
        obs, info = env.reset(seed=0, options={"scenario": "cooperative-left"})
        expert = ScriptedExpert(env.task.physics.start[0])
        replaced = []
        for _ in range(400):
            action = expert(obs)[0]
            action[1] = abs(action[1])  # always towards the worker (+y): the wrong way
            hinted = info["hint"].copy(), info["correction"].copy()
            obs, _, terminated, truncated, info = env.step(action)
            executed = info["executed_action"]
            assert np.array_equal(env.task.action[0], executed)  # what the robot did
            if info["action_corrected"].any():
                replaced.append((action.copy(), executed.copy(), hinted))
            if terminated or truncated:
                return replaced, info
        return replaced, info

    replaced, info = wrong_way(corrective=False)
    assert replaced == [] and info["verdict"] == "failure"
    replaced, info = wrong_way(corrective=True)
    assert replaced
    for action, executed, (hint, correction) in replaced:
        assert hint[1] == -1 and correction[1] == pytest.approx(-0.015)
        assert executed[1] == pytest.approx(-0.015)  # replaced by the correction
        assert executed[0] == pytest.approx(action[0])  # the other component is the agent's


def test_the_action_reach_is_what_the_controller_moves_in_one_tick():
    from cep_supervisor.adapters.sim.physics import PhysicsConfig
    from cep_supervisor.adapters.sim.task import TaskConfig

    env = HriDisassemblyVectorEnv(1)
    low, high = env.action_reach
    np.testing.assert_allclose(high, 0.0025)
    np.testing.assert_allclose(low, -0.0025)
    # an action at the reach moves the TCP as far as one at the action space's bound
    env.reset(seed=0, options={"scenario": "collaborative-left"})
    start = env.task.physics.tcp_true.copy()
    for _ in range(5):
        env.step(high[None])
    at_reach = env.task.physics.tcp_true - start
    env.reset(seed=0, options={"scenario": "collaborative-left"})
    for _ in range(5):
        env.step(env.single_action_space.high[None])
    np.testing.assert_allclose(env.task.physics.tcp_true - start, at_reach, atol=1e-9)
    env.close()
    # a controller faster than the action space: the reach is the whole space
    fast = TaskConfig(physics=PhysicsConfig(max_step=0.05))
    env = HriDisassemblyVectorEnv(1, config=fast)
    np.testing.assert_allclose(env.action_reach[1], env.single_action_space.high)
    env.close()


def test_state_messages_are_valid_samples_of_the_wire_protocol():
    env = HriDisassemblyEnv()
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([0.0, 0.001], dtype=np.float32))
    msg = state_message(env.task, 0, env=42, reset=False)
    sample = P.parse_state(P.unpack(P.pack(msg)))
    assert sample.env == 42 and sample.step == 3 and sample.seq == 3
    assert sample.fields["keypoints"].shape == (17, 3)
    assert set(sample.fields) == set(MODEL.fields)


def test_over_zenoh_the_daemon_judges_exactly_as_the_engine_in_process():
    def rewards(supervisor, n=2):
        envs = HriDisassemblyVectorEnv(n, supervisor=supervisor, scenario="cooperative-left")
        obs, _ = envs.reset(seed=3)
        expert = ScriptedExpert(envs.task.physics.start)
        out = []
        for _ in range(120):
            obs, reward, terminated, truncated, info = envs.step(expert(obs))
            out.append((reward.copy(), info["hint"].copy()))
        return out

    local = rewards(None)
    with daemon() as (_, port):
        c = client(port)
        lock_step = rewards(ZenohSupervisor(c, env_base=100, timeout=10))
        batched = rewards(ZenohSupervisor(c, env_base=200, group="sim", timeout=10))
        status = c.status(timeout=5)[0]
        c.close()
    for (r0, h0), (r1, h1), (r2, h2) in zip(local, lock_step, batched, strict=True):
        np.testing.assert_array_equal(r0, r1)
        np.testing.assert_array_equal(r0, r2)
        np.testing.assert_array_equal(h0, h1)
        np.testing.assert_array_equal(h0, h2)
    assert status["feedback_out"] == 2 * 2 * 121  # two runs of two envs: reset + 120 steps


def test_the_sim_command_runs_against_a_daemon():
    with daemon() as (_, port):
        out = subprocess.run(
            [
                sys.executable, "-m", "cep_supervisor.cli", "sim", "--episodes", "3",
                "--envs", "3", "--supervisor", "zenoh", "--connect", f"tcp/127.0.0.1:{port}",
                "--scenario", "collaborative-right", "-q",
            ],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "success rate: 100.0% (expert policy)" in out.stdout


def test_the_sim_command_says_when_no_daemon_answers():
    out = subprocess.run(
        [sys.executable, "-m", "cep_supervisor.cli", "sim", "--supervisor", "zenoh",
         "--connect", "tcp/127.0.0.1:9", "--timeout", "1", "-q"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "no supervisor" in out.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["sim", "--link", "--envs", "2", "-q"], "--link drives one robot: use --envs 1"),
        (["sim", "--drop", "1.5", "-q"], "drop must be a probability in [0, 1] (got 1.5)"),
        (["skeleton", "--latency", "-1"], "latency must be >= 0 frames (got -1)"),
    ],
)
def test_bad_command_line_settings_are_clear_errors(args, message):
    out = subprocess.run(
        [sys.executable, "-m", "cep_supervisor.cli", *args],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert message in out.stderr


def test_the_vector_env_keeps_the_scenario_of_its_reset_for_its_autoresets():
    env = HriDisassemblyVectorEnv(2)
    env.reset(seed=3, options={"scenario": "collaborative-right"})
    rng = np.random.default_rng(0)
    episodes = 0
    while episodes < 4:  # random actions: short episodes, failures mostly
        _, _, terminated, truncated, _ = env.step(rng.uniform(-0.02, 0.02, (2, 2)))
        episodes += int((terminated | truncated).sum())
        np.testing.assert_array_equal(env.task.worker.mode, [1.0, 1.0])  # collaborative
        np.testing.assert_array_equal(env.task.worker.side, [-1, -1])  # right
    env.close()
