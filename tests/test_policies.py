"""The agents and the feedback modes."""

from __future__ import annotations

import csv
import json
import re
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

from cep_supervisor.policies.buffer import ReplayBuffer
from cep_supervisor.policies.ddpg import DDPG
from cep_supervisor.policies.modes import MODES, DecaySchedule, Feedback
from cep_supervisor.policies.ppo import PPO, gae
from cep_supervisor.policies.presets import CPU
from cep_supervisor.policies.sac import SAC
from cep_supervisor.policies.train import Run, load, train

N_OBS, N_ACT = 4, 2


def bandit(rng, n):
    """A one-step task: the best action is 0.6 * obs[:, :2]; reward = -squared error."""
    obs = rng.uniform(-1, 1, (n, N_OBS)).astype(np.float32)
    return obs, 0.6 * obs[:, :2]


def bandit_reward(obs, action):
    return -((action - 0.6 * obs[:, :2]) ** 2).sum(axis=1)


def off_policy_gain(agent, updates=400):
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(5000, N_OBS, N_ACT, rng)
    for _ in range(20):
        obs, _ = bandit(rng, 100)
        action = rng.uniform(-1, 1, (100, N_ACT)).astype(np.float32)
        nothing = np.zeros((100, N_ACT))  # no hint, no correction
        buf.add(obs, action, bandit_reward(obs, action), obs, np.ones(100), nothing, nothing)
        agent.observe(obs)
    test_obs, _ = bandit(np.random.default_rng(1), 500)
    before = bandit_reward(test_obs, agent.act(test_obs, deterministic=True)).mean()
    for _ in range(updates):
        agent.update(buf.sample(128))
    after = bandit_reward(test_obs, agent.act(test_obs, deterministic=True)).mean()
    return before, after


@pytest.mark.parametrize("make", [
    lambda: SAC(N_OBS, N_ACT, replace(CPU["sac"], lr=3e-3), seed=0),
    lambda: DDPG(N_OBS, N_ACT, replace(CPU["ddpg"], lr=3e-3), seed=0),
], ids=["sac", "ddpg"])  # fmt: skip
def test_off_policy_updates_improve_a_simple_objective(make):
    before, after = off_policy_gain(make())
    assert after > before + 0.1 and after > -0.1


def one_step_rollout(agent, obs, action, reward=None, hint=None, corrected=None, logp=None):
    """A PPO rollout of one step of len(obs) environments, each episode ending there (so no
    bootstrap): log-probabilities and values from the agent unless `logp` is given; reward,
    hint and corrected default to zeros (per-component ones may be given per row)."""
    k = len(obs)
    own_logp, value = agent.log_prob_and_value(obs, action)

    def rows(x, shape):  # a value for every row (a writable copy: torch takes no read-only)
        return np.array(np.broadcast_to(0.0 if x is None else x, shape), np.float32)[None]

    return {
        "obs": obs[None], "action": action[None],
        "logp": own_logp[None] if logp is None else rows(logp, own_logp.shape),
        "value": value[None], "reward": rows(reward, (k,)),
        "done": np.ones((1, k), np.float32), "reset": np.ones((1, k), np.float32),
        "final_value": np.zeros((1, k)), "hint": rows(hint, (k, N_ACT)),
        "corrected": rows(corrected, (k, N_ACT)), "last_value": np.zeros(k),
    }  # fmt: skip


def test_ppo_updates_improve_a_simple_objective():
    agent = PPO(N_OBS, N_ACT, replace(CPU["ppo"], lr=3e-3, epochs=10, minibatch=64), seed=0)
    rng = np.random.default_rng(0)
    test_obs, _ = bandit(np.random.default_rng(1), 500)
    before = bandit_reward(test_obs, agent.act(test_obs, deterministic=True)).mean()
    for _ in range(15):
        obs, _ = bandit(rng, 256)
        agent.observe(obs)
        action = agent.act(obs)
        reward = bandit_reward(obs, action).astype(np.float32)
        agent.update(one_step_rollout(agent, obs, action, reward))
    after = bandit_reward(test_obs, agent.act(test_obs, deterministic=True)).mean()
    assert after > before + 0.1


@pytest.mark.parametrize("make", [
    lambda: SAC(N_OBS, N_ACT, replace(CPU["sac"], lr=1e-2, hint_weight=50.0), seed=0),
    lambda: DDPG(N_OBS, N_ACT, replace(CPU["ddpg"], lr=1e-2, hint_weight=50.0), seed=0),
], ids=["sac", "ddpg"])  # fmt: skip
def test_the_hint_gradient_term_moves_the_action_mean_the_hinted_way(make):
    agent = make()
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (256, N_OBS)).astype(np.float32)
    agent.observe(obs)
    hint = np.zeros((256, N_ACT), np.float32)
    hint[:, 0] = 1.0  # component 0: more; component 1: no hint
    batch = {
        "obs": torch.as_tensor(obs), "next_obs": torch.as_tensor(obs),
        "action": torch.zeros(256, N_ACT), "reward": torch.zeros(256), "done": torch.ones(256),
        "hint": torch.as_tensor(hint), "corrected": torch.zeros(256, N_ACT),
    }  # fmt: skip
    before = agent.act(obs, deterministic=True).mean(axis=0)
    for _ in range(60):
        agent.update(batch, use_hints=True)
    after = agent.act(obs, deterministic=True).mean(axis=0)
    assert after[0] > before[0] + 0.2  # towards a + h * e = +0.5
    assert after[0] == pytest.approx(0.5, abs=0.2)
    # and without the hints the same updates do not push it there
    agent2 = make()
    agent2.observe(obs)
    for _ in range(60):
        agent2.update(batch, use_hints=False)
    assert agent2.act(obs, deterministic=True).mean(axis=0)[0] < after[0] - 0.2


def _imitation_batch(agent, on_policy: bool):
    """256 states where component 1 was a correction executed (-0.75) and component 0 the
    agent's own action (+0.5); no reward, no hint."""
    obs = np.random.default_rng(0).uniform(-1, 1, (256, N_OBS)).astype(np.float32)
    agent.norm.update(torch.as_tensor(obs))  # the statistics before and after the updates
    action = np.tile(np.float32([0.5, -0.75]), (256, 1))
    corrected = np.tile(np.float32([0.0, 1.0]), (256, 1))
    if on_policy:
        batch = one_step_rollout(agent, obs, action, corrected=corrected)
    else:
        batch = {
            "obs": torch.as_tensor(obs), "next_obs": torch.as_tensor(obs),
            "action": torch.as_tensor(action), "reward": torch.zeros(256),
            "done": torch.ones(256), "hint": torch.zeros(256, N_ACT),
            "corrected": torch.as_tensor(corrected),
        }  # fmt: skip
    return obs, batch


@pytest.mark.parametrize("make", [
    lambda: SAC(N_OBS, N_ACT, replace(CPU["sac"], lr=3e-3, imitation_weight=50.0), seed=0),
    lambda: DDPG(N_OBS, N_ACT, replace(CPU["ddpg"], lr=3e-3, imitation_weight=50.0), seed=0),
    lambda: PPO(N_OBS, N_ACT, replace(CPU["ppo"], lr=1e-2, imitation_weight=50.0, epochs=4),
                seed=0),
], ids=["sac", "ddpg", "ppo"])  # fmt: skip
def test_the_imitation_term_pulls_the_mean_to_the_executed_correction_only(make):
    moved = {}
    for imitate in (True, False):
        agent = make()
        obs, batch = _imitation_batch(agent, agent.on_policy)
        for _ in range(1 if agent.on_policy else 100):
            agent.update(batch, imitate=imitate)
        moved[imitate] = agent.act(obs, deterministic=True).mean(axis=0)
    assert moved[True][1] == pytest.approx(-0.75, abs=0.2)  # the corrected component
    assert abs(moved[False][1] + 0.75) > 0.2  # the same updates without the term: elsewhere
    assert abs(moved[True][0] - 0.5) > 0.2  # the agent's own component (+0.5): not cloned


def test_ppo_learns_from_what_the_behaviour_policy_saw_and_sampled():
    """The normaliser is frozen while a rollout is collected and learnt from, so before any
    gradient step the ratio is 1 (with lr = 0 the clipped loss is minus the mean normalised
    advantage: 0); and a sampled action is not clamped before its log-probability is taken."""
    agent = PPO(N_OBS, N_ACT, replace(CPU["ppo"], lr=0.0, epochs=1, minibatch=256), seed=0)
    obs = np.random.default_rng(0).uniform(5, 10, (256, N_OBS)).astype(np.float32)
    mean = agent.norm.mean.clone()
    agent.observe(obs)
    assert torch.equal(agent.norm.mean, mean)  # not while the rollout is collected
    action = agent.act(obs)
    assert np.abs(action).max() > 1.0 and np.abs(agent.act(obs, deterministic=True)).max() <= 1
    rollout = one_step_rollout(agent, obs, action, np.linspace(-1, 1, 256, dtype=np.float32))
    stats = agent.update(rollout)
    assert stats["policy_loss"] == pytest.approx(0.0, abs=1e-6)
    assert not torch.equal(agent.norm.mean, mean)  # taken in after the update


def test_the_training_loop_gives_ppo_its_unclamped_sample(tmp_path, monkeypatch):
    """Where no correction replaced it, PPO's rollout holds the action it sampled, not the
    action clamped to the bounds: its log-probability must be the sample's."""
    seen = []
    original = PPO.log_prob_and_value

    def spy(self, obs, action):
        seen.append(np.array(action))
        return original(self, obs, action)

    monkeypatch.setattr(PPO, "log_prob_and_value", spy)
    run = Run(agent="ppo", feedback="evaluative", steps=512, envs=2, out=str(tmp_path),
              eval_every=10_000, eval_episodes=2)  # fmt: skip
    train(run, eval_at_end=False)
    assert np.abs(np.concatenate(seen)).max() > 1.0


def test_ppo_stays_finite_when_an_executed_action_was_improbable():
    """An executed action of the agent's own can be far from the policy (a policy whose
    standard deviation has shrunk): its behaviour log-probability is tiny, and the update must
    not turn the weights into NaN."""
    agent = PPO(N_OBS, N_ACT, replace(CPU["ppo"], epochs=4, minibatch=64), seed=0)
    obs = np.random.default_rng(0).uniform(-1, 1, (256, N_OBS)).astype(np.float32)
    agent.observe(obs)
    action = np.ones((256, N_ACT), np.float32)
    reward = np.linspace(-50, 20, 256, dtype=np.float32)
    agent.update(one_step_rollout(agent, obs, action, reward, logp=-500.0))
    state = agent.state_dict()
    weights = [*state["actor"].values(), state["log_std"], *state["critic"].values()]
    assert all(torch.isfinite(w).all() for w in weights)
    assert np.isfinite(agent.act(obs, deterministic=True)).all()


def test_ppo_actor_step_does_not_depend_on_the_scale_of_the_returns():
    """Advantages are normalised, so the actor's update is the same for returns 100 times
    larger; only the critic's loss grows. Clipped together, the critic's gradient norm would
    set the clip and shrink the actor's step with the returns' scale."""
    actors = []
    for scale in (1.0, 100.0):
        agent = PPO(N_OBS, N_ACT, replace(CPU["ppo"], epochs=2, minibatch=64), seed=0)
        obs = np.random.default_rng(0).uniform(-1, 1, (256, N_OBS)).astype(np.float32)
        agent.observe(obs)
        action = agent.act(obs)
        rollout = one_step_rollout(agent, obs, action, np.linspace(-50, 20, 256))
        rollout["reward"] *= scale
        rollout["value"] *= scale  # so that the advantages scale with it, exactly
        stats = agent.update(rollout)
        actors.append(agent.state_dict()["actor"])
        assert stats["critic_grad"] > stats["actor_grad"]  # norms before their clips
    for name, weight in actors[0].items():
        torch.testing.assert_close(weight, actors[1][name], rtol=1e-4, atol=1e-6)


def test_ppo_takes_its_ratio_over_the_components_it_chose():
    """A component the supervisor replaced was not drawn from the policy: it has no place in
    the ratio. With every component corrected (and no imitation term) the surrogate has
    nothing to say, so the actor stays as it was while the critic learns; the same rollout
    with the agent's own actions moves the actor; with only component 1 corrected, the actor's
    output for component 1 (the last layer's row and bias) and its log std stay as they were."""
    changed = {}
    for corrected in ([1.0, 1.0], [0.0, 0.0], [0.0, 1.0]):
        agent = PPO(N_OBS, N_ACT, replace(CPU["ppo"], epochs=4, minibatch=64), seed=0)
        obs = np.random.default_rng(0).uniform(-1, 1, (256, N_OBS)).astype(np.float32)
        agent.observe(obs)
        action = np.tile(np.float32([0.9, -0.9]), (256, 1))  # far in the policy's tails
        reward = np.linspace(-50, 20, 256, dtype=np.float32)
        rollout = one_step_rollout(agent, obs, action, reward, corrected=np.float32(corrected))
        before = {k: v.clone() for k, v in agent.state_dict()["actor"].items()}
        critic = {k: v.clone() for k, v in agent.state_dict()["critic"].items()}
        log_std = agent.log_std.detach().clone()
        agent.update(rollout)
        state = agent.state_dict()
        last = [k for k in before if k.endswith(".weight")][-1].rsplit(".", 1)[0]
        w, b = f"{last}.weight", f"{last}.bias"  # the actor's output layer
        after = state["actor"]
        changed[tuple(corrected)] = {
            "actor": any(not torch.equal(before[k], v) for k, v in after.items()),
            "critic": any(not torch.equal(critic[k], v) for k, v in state["critic"].items()),
            "row": [not (torch.equal(before[w][i], after[w][i])
                         and torch.equal(before[b][i], after[b][i])) for i in range(N_ACT)],
            "log_std": (state["log_std"] != log_std).tolist(),
        }  # fmt: skip
    assert changed[1.0, 1.0] == {"actor": False, "critic": True, "row": [False, False],
                                 "log_std": [False, False]}  # fmt: skip
    assert changed[0.0, 0.0]["actor"] and changed[0.0, 0.0]["row"] == [True, True]
    assert changed[0.0, 1.0]["row"] == [True, False]
    assert changed[0.0, 1.0]["log_std"] == [True, False]


def test_ppo_hint_term_moves_its_mean_too():
    agent = PPO(N_OBS, N_ACT, replace(CPU["ppo"], lr=1e-2, hint_weight=50.0, epochs=4), seed=0)
    obs = np.random.default_rng(0).uniform(-1, 1, (256, N_OBS)).astype(np.float32)
    agent.observe(obs)
    action = np.zeros((256, N_ACT), np.float32)
    rollout = one_step_rollout(agent, obs, action, hint=np.float32([0.0, -1.0]))
    before = agent.act(obs, deterministic=True).mean(axis=0)
    agent.update(rollout, use_hints=True)
    after = agent.act(obs, deterministic=True).mean(axis=0)
    assert after[1] < before[1] - 0.2


def test_gae_does_not_bootstrap_across_episodes():
    rollout = {
        "reward": np.array([[1.0], [1.0], [1.0]]),
        "value": np.array([[0.5], [0.5], [0.5]]),
        "done": np.array([[0.0], [1.0], [0.0]]),  # terminated at t=1
        "reset": np.array([[0.0], [1.0], [1.0]]),  # truncated at t=2
        "final_value": np.array([[0.0], [0.0], [2.0]]),
        "last_value": np.array([9.0]),  # the next episode's: never used for t=2
    }
    adv, ret = gae(rollout, gamma=1.0, lam=1.0)
    assert ret[2, 0] == pytest.approx(1.0 + 2.0)  # truncated: bootstraps from its own last state
    assert ret[1, 0] == pytest.approx(1.0)  # terminated: nothing after
    assert ret[0, 0] == pytest.approx(2.0)


# ------------------------------------------------------------------------------ the modes
def test_each_mode_executes_what_it_says():
    low, high = np.array([-0.02, -0.02]), np.array([0.02, 0.02])
    action = np.array([[0.01, 0.01], [0.01, 0.01]])
    correction = np.array([[0.0, -0.015], [0.0, 0.015]])
    corrects = np.array([[False, True], [False, False]])
    rng = np.random.default_rng(0)
    for mode in ("evaluative", "hint-gradient"):
        executed, replaced = Feedback(mode, low, high, rng).executed(action, correction, corrects)
        np.testing.assert_array_equal(executed, action)
        assert not replaced.any()
    for mode in ("corrective", "corrective-imitation"):
        executed, replaced = Feedback(mode, low, high, rng).executed(action, correction, corrects)
        np.testing.assert_array_equal(executed, [[0.01, -0.015], [0.01, 0.01]])
        np.testing.assert_array_equal(replaced, corrects)
    assert Feedback("hint-gradient", low, high, rng).uses_hints
    assert Feedback("corrective-imitation", low, high, rng).imitates
    assert not any(Feedback(m, low, high, rng).imitates for m in MODES[:4])
    executed, replaced = Feedback("intervention", low, high, rng).executed(action, correction,
                                                                           corrects)  # fmt: skip
    np.testing.assert_array_equal(executed, [[0.01, -0.015], [0.01, 0.01]])
    with pytest.raises(ValueError, match="unknown feedback mode"):
        Feedback("sometimes", low, high, rng)


def test_an_intervention_holds_a_correction_for_its_ticks_and_is_imitated():
    low, high = np.array([-0.02, -0.02]), np.array([0.02, 0.02])
    fb = Feedback("intervention", low, high, np.random.default_rng(0), hold=3)
    assert fb.imitates and not fb.uses_hints
    action = np.full((2, 2), 0.01)
    nothing = np.zeros((2, 2), dtype=bool)
    correction = np.array([[0.0, -0.015], [0.0, 0.0]])
    given = np.array([[False, True], [False, False]])
    seen = [fb.executed(action, correction, given)]  # the correction, given once
    seen += [fb.executed(action, np.zeros((2, 2)), nothing) for _ in range(3)]
    held = [replaced[0, 1] for _, replaced in seen]
    assert held == [True, True, True, False]  # executed for 3 ticks, then the agent's again
    assert all(executed[0, 1] == -0.015 for executed, _ in seen[:3])
    assert seen[3][0][0, 1] == 0.01 and not any(replaced[1].any() for _, replaced in seen)
    fb.executed(action, correction, given)
    fb.episodes_ended([False], rows=np.array([0]))  # a new episode holds nothing
    assert not fb.executed(action, np.zeros((2, 2)), nothing)[1].any()
    with pytest.raises(ValueError, match="hold=0"):
        Feedback("intervention", low, high, np.random.default_rng(0), hold=0)


def test_decay_corrects_less_as_the_agent_succeeds():
    schedule = DecaySchedule(window=10, p_min=0.1)
    assert schedule.p == 1.0
    schedule.record([True] * 5 + [False] * 5)
    assert schedule.p == pytest.approx(0.5)
    schedule.record([True] * 10)
    assert schedule.p == pytest.approx(0.1)  # never below p_min
    fb = Feedback("decay", np.array([-1.0]), np.array([1.0]), np.random.default_rng(0), schedule)
    corrects = np.ones((2000, 1), dtype=bool)
    _, replaced = fb.executed(np.zeros((2000, 1)), np.ones((2000, 1)), corrects)
    assert replaced.mean() == pytest.approx(0.1, abs=0.03)


# ------------------------------------------------------------------------- training runs
def record_env_actions(monkeypatch) -> list:
    """The actions every HRI vector environment is stepped with from now on, in order."""
    from cep_supervisor.adapters.sim import env as sim_env

    actions = []
    step = sim_env.HriDisassemblyVectorEnv.step

    def record(self, given):
        actions.append(np.array(given))
        return step(self, given)

    monkeypatch.setattr(sim_env.HriDisassemblyVectorEnv, "step", record)
    return actions


def test_the_executed_correction_is_what_is_stored_and_learnt_from(tmp_path, monkeypatch):
    stored = []
    original = ReplayBuffer.add

    def spy(self, obs, action, reward, next_obs, done, hint, corrected):
        stored.append(np.array(action))
        original(self, obs, action, reward, next_obs, done, hint, corrected)

    monkeypatch.setattr(ReplayBuffer, "add", spy)
    executed = record_env_actions(monkeypatch)
    # an agent that always pushes +y: the supervisor corrects it in half the situations
    monkeypatch.setitem(CPU, "sac", replace(CPU["sac"], learning_starts=0, batch=16))
    monkeypatch.setattr(
        SAC, "act", lambda self, obs, deterministic=False: np.tile([0.0, 1.0], (len(obs), 1))
    )
    run = Run(agent="sac", feedback="corrective", steps=1200, envs=4, out=str(tmp_path),
              eval_every=10_000, eval_episodes=2)  # fmt: skip
    train(run)
    n = len(stored)
    ours = np.array(executed[:n])  # the training env's steps come first
    np.testing.assert_allclose(np.array(stored), np.clip(ours / 0.02, -1, 1), atol=1e-6)
    assert np.isclose(np.abs(np.array(stored)), 0.75).any()  # some were corrections (0.015 m)


@pytest.mark.parametrize("agent", ["sac", "ddpg", "ppo"])
@pytest.mark.parametrize("mode", MODES)
def test_smoke_training_run_of_every_agent_in_every_mode(tmp_path, agent, mode):
    run = Run(agent=agent, feedback=mode, steps=2048 if agent == "ppo" else 1100, envs=2,
              out=str(tmp_path), eval_every=10_000, eval_episodes=2)  # fmt: skip
    result = train(run)
    assert result["steps"] >= run.steps
    with open(tmp_path / "learning_curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and 0.0 <= float(rows[-1]["eval_success"]) <= 1.0
    restored, back, scale = load(tmp_path / "last.pt")
    assert back.agent == agent and back.feedback == mode
    obs = np.zeros((3, 65), np.float32)
    assert restored.act(obs, deterministic=True).shape == (3, 2)
    # the checkpoint keeps the range its actions were trained in (presets: `action_range`)
    np.testing.assert_allclose(scale.half, 0.0025 if agent == "ppo" else 0.02)
    np.testing.assert_allclose(scale.mid, 0.0)


def test_a_checkpoint_from_before_the_scale_was_kept_acts_in_the_action_space(tmp_path):
    """Checkpoints saved before the scale was kept were trained over the action space: PPO's,
    whose preset now says "reach", must load in "space", and a run of then (no
    `action_range`) must load at all."""
    run = asdict(Run(agent="ppo", feedback="evaluative", out=str(tmp_path)))
    del run["action_range"]
    state = PPO(65, 2, CPU["ppo"]).state_dict()
    torch.save({"run": run, "state": state, "step": 8, "eval_success": 0.0}, tmp_path / "old.pt")
    agent, back, scale = load(tmp_path / "old.pt")
    np.testing.assert_allclose(scale.half, 0.02)
    assert back.action_range == agent.config.action_range == "space"


def test_an_unknown_action_range_is_a_clear_error(tmp_path):
    from cep_supervisor.policies.train import agent_config

    with pytest.raises(ValueError, match="unknown action range 'fast'; one of space, reach"):
        agent_config(Run(agent="ppo", action_range="fast"))
    with pytest.raises(ValueError, match="unknown action range"):
        train(Run(agent="sac", action_range="fast", steps=8, envs=2, out=str(tmp_path)))


def test_steps_count_every_environment_and_best_is_the_latest_of_tied_evaluations(
    tmp_path, monkeypatch
):
    """`--steps 64 --envs 4` is 16 ticks of the 4 environments, evaluated every 16 steps
    (docs/policies.md); where every evaluation ties, best.pt is the latest of them, last.pt's.
    They tie here by construction: no update before SAC's first 1,000 steps, so the same
    policy plays the same episodes (`eval_seeds="fixed"`) at every evaluation."""
    from cep_supervisor.policies.wrapper import SupervisorVectorEnv

    ticks, step = [], SupervisorVectorEnv.step

    def counted(self, action):
        if len(action) == 4:  # the training environments (the evaluations step 2)
            ticks.append(len(action))
        return step(self, action)

    monkeypatch.setattr(SupervisorVectorEnv, "step", counted)
    reacher = {"env": "Reacher-v5", "model": "examples/reacher",  # episodes of 50 ticks
               "fields": "cep_supervisor.models.examples.reacher_fields:fields"}  # fmt: skip
    run = Run(agent="sac", feedback="evaluative", steps=64, envs=4, out=str(tmp_path),
              eval_every=16, eval_episodes=2, eval_seeds="fixed", **reacher)  # fmt: skip
    assert train(run)["steps"] == 64
    assert len(ticks) == 16
    with open(tmp_path / "learning_curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(row["step"]) for row in rows] == [16, 32, 48, 64]
    assert len({row["eval_success"] for row in rows}) == 1  # every evaluation ties
    best, last = (torch.load(tmp_path / n, weights_only=True) for n in ("best.pt", "last.pt"))
    assert best["step"] == last["step"] == 64


@pytest.mark.parametrize("eval_seeds, expected", [("by-step", [10_256, 10_512]),
                                                   ("fixed", [10_000, 10_000])])  # fmt: skip
def test_the_evaluations_take_other_episodes_each_time_or_the_same(
    tmp_path, monkeypatch, eval_seeds, expected
):
    import cep_supervisor.policies.train as train_module

    seeds, original = [], train_module.evaluate_episodes

    def spy(agent, scale, episodes, seed, envs, **kwargs):
        seeds.append(seed)
        return original(agent, scale, episodes, seed, envs, **kwargs)

    monkeypatch.setattr(train_module, "evaluate_episodes", spy)
    run = Run(agent="sac", feedback="evaluative", steps=512, envs=2, out=str(tmp_path),
              eval_every=256, eval_episodes=2, eval_seeds=eval_seeds)  # fmt: skip
    train(run)
    assert seeds == expected
    with pytest.raises(ValueError, match="unknown eval_seeds 'same'"):
        train(Run(agent="sac", eval_seeds="same", steps=8, envs=2, out=str(tmp_path)))


def test_hyperparameter_overrides_take_the_presets_types_and_stay_with_the_checkpoint(tmp_path):
    from cep_supervisor.policies.train import agent_config, parse_overrides

    overrides = parse_overrides(["imitation_weight=5", " epochs = 2 "])
    assert overrides == {"imitation_weight": "5", "epochs": "2"}
    config = agent_config(Run(agent="ppo", overrides=overrides))
    assert (config.imitation_weight, config.epochs, config.minibatch) == (5.0, 2, 256)
    assert type(config.epochs) is int
    with pytest.raises(ValueError, match="PPOConfig has no hyperparameter 'ou_sigma'; one of"):
        agent_config(Run(agent="ppo", overrides={"ou_sigma": "0.1"}))
    with pytest.raises(ValueError, match="epochs='2.5': int expected"):
        agent_config(Run(agent="ppo", overrides={"epochs": "2.5"}))
    with pytest.raises(ValueError, match="expected NAME=VALUE"):
        parse_overrides(["epochs"])
    with pytest.raises(ValueError, match="epochs=2.7: int expected"):  # from code: not cut to 2
        agent_config(Run(agent="ppo", overrides={"epochs": 2.7}))
    assert agent_config(Run(agent="ppo", overrides={"epochs": 2})).epochs == 2
    with pytest.raises(ValueError, match="disagree"):
        agent_config(Run(agent="ppo", action_range="reach", overrides={"action_range": "space"}))
    run = Run(agent="ppo", feedback="evaluative", steps=512, envs=2, out=str(tmp_path),
              eval_every=512, eval_episodes=2, overrides={"epochs": "1", "lr": "1e-4"})  # fmt: skip
    train(run)
    agent, back, _ = load(tmp_path / "last.pt")
    assert back.overrides == {"epochs": "1", "lr": "1e-4"}
    assert (agent.config.epochs, agent.config.lr) == (1, 1e-4)


def test_ppo_acts_within_the_controllers_reach(tmp_path, monkeypatch):
    """With `action_range = "reach"` every sampled action the environment is given is one the
    controller executes whole (+-2.5 mm a tick)."""
    given = record_env_actions(monkeypatch)
    run = Run(agent="ppo", feedback="evaluative", steps=512, envs=2, out=str(tmp_path),
              eval_every=10_000, eval_episodes=2)  # fmt: skip
    train(run, eval_at_end=False)
    given = np.concatenate(given)
    assert np.abs(given).max() <= 0.0025 + 1e-12


class FieldsOnly(__import__("gymnasium").Env):
    """The HRI task without a supervisor: it only reports its sample fields in info."""

    def __init__(self):
        from cep_supervisor.adapters.sim.env import HriDisassemblyEnv
        from cep_supervisor.adapters.sim.task import HriTask

        reference = HriDisassemblyEnv()
        self.observation_space, self.action_space = (
            reference.observation_space,
            reference.action_space,
        )
        self.task = HriTask(1)

    def _info(self):
        return {"fields": {k: v[0].copy() for k, v in self.task.fields().items()}}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.task.reset(0, self.np_random, (options or {}).get("scenario"))
        return self.task.observation()[0], self._info()

    def step(self, action):
        self.task.step(np.clip(np.asarray(action, np.float64), -0.02, 0.02)[None])
        return self.task.observation()[0], 0.0, False, False, self._info()


def test_the_wrapper_gives_any_env_the_supervisors_reward_and_corrections():
    from cep_supervisor.adapters.sim.controllers import ScriptedExpert
    from cep_supervisor.adapters.sim.env import HriDisassemblyEnv
    from cep_supervisor.policies.wrapper import SupervisorWrapper

    wrapped = SupervisorWrapper(FieldsOnly(), "hri_disassembly")
    reference = HriDisassemblyEnv()
    obs_w, info_w = wrapped.reset(seed=4, options={"scenario": "collaborative-left"})
    obs_r, _ = reference.reset(seed=4, options={"scenario": "collaborative-left"})
    expert = ScriptedExpert(reference.task.physics.start[0])
    while True:
        action = expert(obs_r)[0]
        obs_w, r_w, term_w, _, info_w = wrapped.step(action)
        obs_r, r_r, term_r, _, info_r = reference.step(action)
        assert r_w == r_r and term_w == term_r
        np.testing.assert_array_equal(info_w["hint"], info_r["hint"])
        if term_r:
            break
    assert info_w["verdict"] == "success"
    gym = __import__("gymnasium")
    with pytest.raises(ValueError, match="no info\\['fields'\\]"):  # two actions, no fields
        SupervisorWrapper(gym.make("Reacher-v5"), "hri_disassembly").reset()
    with pytest.raises(ValueError, match="Discrete"):
        SupervisorWrapper(gym.make("CartPole-v1"), "hri_disassembly")


def test_train_and_eval_commands(tmp_path, capsys, monkeypatch):
    from cep_supervisor import cli
    from cep_supervisor.cli import main

    monkeypatch.setattr(cli, "PROGRESS_LINE_S", 0.0)  # a line at every step, into the log
    out = tmp_path / "run"
    assert main(["train", "--agent", "ddpg", "--feedback", "decay", "--steps", "1100",
                 "--envs", "2", "--eval-every", "1000", "--eval-episodes", "2",
                 "--out", str(out), "--action-range", "reach", "--set", "lr=1e-4",
                 "--eval-seeds", "fixed"]) == 0  # fmt: skip
    printed = capsys.readouterr()
    log = printed.err.splitlines()  # no terminal: progress lines, not a bar
    assert re.fullmatch(r"step 2/1100 \(0%\), \d+ steps/s, 0 episodes; success: last 0 "
                        r"training episodes -, last evaluation -", log[0])  # fmt: skip
    assert any(line.startswith("step 1000: eval success") for line in log)
    assert re.search(r", last evaluation \d+%$", log[-2])  # after the first one
    assert "ddpg decay, 1100 steps (" in printed.out
    assert "succeeded in" in printed.out and "of 2 evaluation episodes" in printed.out
    assert json.loads((out / "run.json").read_text())["agent"] == "ddpg"
    assert main(["eval", str(out / "best.pt"), "--episodes", "3", "--envs", "3"]) == 0
    assert "over 3 episodes" in capsys.readouterr().out
    agent, run, scale = load(out / "best.pt")  # trained in the reach, and loaded in it
    assert run.action_range == "reach" and agent.config.action_range == "reach"
    np.testing.assert_allclose(scale.half, 0.0025)
    assert run.overrides == {"lr": "1e-4"} and agent.config.lr == 1e-4
    assert run.eval_seeds == "fixed"


@pytest.mark.parametrize("argv, message", [
    (["--set", "lr"], "--set 'lr': expected NAME=VALUE"),
    (["--set", "ou_sigma=0.1"], "PPOConfig has no hyperparameter 'ou_sigma'"),
    (["--set", "epochs=two"], "epochs='two': int expected"),
    (["--action-range", "space", "--set", "action_range=reach"], "disagree"),
])  # fmt: skip
def test_train_command_rejects_a_bad_override_before_training(tmp_path, argv, message):
    from cep_supervisor.cli import main

    with pytest.raises(SystemExit, match=message):
        main(["train", "--agent", "ppo", "--out", str(tmp_path / "run"), *argv])
    assert not (tmp_path / "run").exists()  # nothing trained, nothing written


@pytest.mark.parametrize(
    "make",
    [
        lambda: SAC(N_OBS, N_ACT, CPU["sac"], seed=0),
        lambda: DDPG(N_OBS, N_ACT, CPU["ddpg"], seed=0),
        lambda: PPO(N_OBS, N_ACT, CPU["ppo"], seed=0),
    ],
    ids=["sac", "ddpg", "ppo"],
)
def test_a_deterministic_action_draws_nothing_from_the_random_stream(make):
    """Evaluations act deterministically: they must not move the stream training draws
    from, or a run's result would depend on how often it is evaluated, not on its seed."""
    agent = make()
    obs = np.random.default_rng(0).uniform(-1, 1, (8, N_OBS)).astype(np.float32)
    noise = getattr(agent, "noise", None)  # DDPG's exploration draws from a numpy generator

    def streams():
        return torch.get_rng_state(), noise and (noise.rng.bit_generator.state, noise.state.copy())

    before = streams()
    first = agent.act(obs, deterministic=True)
    after = streams()
    assert torch.equal(before[0], after[0])
    if noise is not None:
        assert before[1][0] == after[1][0] and np.array_equal(before[1][1], after[1][1])
    np.testing.assert_array_equal(first, agent.act(obs, deterministic=True))


def test_the_learning_curve_says_how_much_the_supervisor_corrected_and_what_the_policy_learnt(
    tmp_path,
):
    """The diagnostic columns: corrections executed only where the mode executes them,
    offered in every mode, and the evaluation with them executed only when asked for."""
    import csv

    rows = {}
    for mode in ("evaluative", "corrective"):
        out = tmp_path / mode
        train(Run(agent="sac", feedback=mode, steps=1024, envs=2, out=str(out), eval_every=1024,
                  eval_episodes=2, eval_corrected=mode == "corrective"))  # fmt: skip
        with open(out / "learning_curve.csv", newline="") as f:
            rows[mode] = list(csv.DictReader(f))[-1]
    plain, corrected = rows["evaluative"], rows["corrective"]
    assert float(plain["corrected_share"]) == 0.0 and plain["correction_gap"] == ""
    assert float(plain["offered_share"]) > 0.0  # the supervisor offers corrections regardless
    assert float(corrected["corrected_share"]) > 0.0
    assert float(corrected["corrected_share"]) <= float(corrected["offered_share"])
    assert float(corrected["correction_gap"]) > 0.0
    assert plain["eval_corrected_success"] == "" and corrected["eval_corrected_success"] != ""
    assert 0.0 <= float(corrected["eval_offered"]) <= 1.0
    assert "to_correction=" in corrected["loss"] and "q_gap=" in corrected["loss"]
    # two episodes that did not succeed are told by what ended them, or "truncated"
    failed = sum(int(kv.split("=")[1]) for kv in plain["eval_failures"].split(";") if kv)
    assert failed == round(2 * (1 - float(plain["eval_success"])))
