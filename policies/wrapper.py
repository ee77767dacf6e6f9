"""The supervisor around any Gymnasium environment, for users of Stable-Baselines3, skrl or
their own loops (`SupervisorWrapper`, one environment), and for this package's training loop
(`SupervisorVectorEnv`, N environments judged in one engine batch per tick).

A sample's fields come from the environment's `info[fields_key]` (a mapping of field name to
value, as in a `cep/<env>/state` message) where it puts them there at `reset` and at every
`step`, else from a fields function `fields(env, obs, info)` (the user's, e.g.
`cep_supervisor.models.examples.reacher_fields:fields`). The engine in this process judges each
sample: the reward becomes the supervisor's consolidated feedback (with its shaping, where the
model has a potential: also `info["shaping"]`), `terminated` its verdict (or the
environment's own), and the info gains `hint`, `correction`, `corrects` (for the next action)
and `verdict`. With `corrective=True` the corrections are executed, and
`info["executed_action"]` is the action executed: the one an agent must learn from.
Stable-Baselines3 stores the action its policy proposed; `policies/sb3.py` has the replay
buffer that stores the executed one instead.

    env = SupervisorWrapper(gym.make("Reacher-v5"), "reacher.toml", fields=reacher_fields)
    model = stable_baselines3.SAC("MlpPolicy", env).learn(10_000)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cep_supervisor.adapters.vector_info import add_final_info
from cep_supervisor.engine import Supervisor
from cep_supervisor.engine.feedback import TERMINATE_NAMES, apply_correction
from cep_supervisor.lang import Model, load_model

from .envcheck import FieldsFunction, check_action_space, sample_fields

REWARDS = ("supervisor", "env")  # what a SupervisorVectorEnv rewards


class SupervisorWrapper(gym.Wrapper):
    def __init__(
        self,
        env: gym.Env,
        model: Model | str,
        *,
        corrective: bool = False,
        fields: FieldsFunction | None = None,
        fields_key: str = "fields",
    ):
        super().__init__(env)
        self.model = load_model(model) if isinstance(model, str) else model
        check_action_space(self.model, env.action_space, f"environment {env}")
        self.supervisor = Supervisor(self.model)
        self.corrective = corrective
        self.fields = fields
        self.fields_key = fields_key
        self.low = np.asarray(self.model.action_low, dtype=np.float64)
        self.high = np.asarray(self.model.action_high, dtype=np.float64)
        self._episode = -1
        self._step = 0
        self._feedback = None

    def _judge(self, obs, info: dict, reset: bool):
        fields = sample_fields(self.env, obs, info, self.fields, self.fields_key)
        batch = {k: v[None] for k, v in fields.items()}
        self._feedback = fb = self.supervisor.step(
            batch, [self._step], [self._episode], reset=[reset]
        )
        info = dict(info)
        info.update(
            hint=fb.hint[0].copy(),
            correction=fb.correction[0].copy(),
            corrects=fb.corrected[0].copy(),
            verdict=TERMINATE_NAMES[int(fb.terminate[0])],
            fired=fb.fired(0),
        )
        if fb.shaping is not None:  # the potentials' part of the reward
            info["shaping"] = float(fb.shaping[0])
        return fb, info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._episode += 1
        self._step = 0
        _, info = self._judge(obs, info, reset=True)
        return obs, info

    def step(self, action):
        executed = np.asarray(action, dtype=np.float64)
        if self.corrective and self._feedback is not None:
            fb = self._feedback
            executed = apply_correction(
                executed, fb.corrected[0], fb.correction[0], self.low, self.high
            )
        obs, _, terminated, truncated, info = self.env.step(
            executed.astype(np.asarray(action).dtype)
        )
        self._step += 1
        fb, info = self._judge(obs, info, reset=False)
        info["executed_action"] = executed
        return obs, float(fb.reward[0]), bool(terminated or fb.terminate[0]), truncated, info


class SupervisorVectorEnv(VectorEnv):
    """N copies of a Gymnasium environment (`gymnasium.make(env_id)`), stepped together and
    judged in one `Supervisor.step` batch per tick; the info layout of the HRI vector
    environment (`adapters/sim/env.py`), so that one training loop serves both.

    Autoreset is SAME_STEP: an episode that ends is reset within the same `step` (its last
    observation and info in `info["final_obs"]`, `info["final_info"]`). A sample's fields are
    read right after its environment stepped, before any reset, so a fields function sees the
    state the sample is of.

    reward: "supervisor" (its feedback, and its verdict ends an episode) or "env" (the
    environment's own reward and ends, the supervisor only judging: the baseline a model's
    feedback is measured against). Either way `info["success"]`/`info["failure"]` are the
    supervisor's verdict, and at an episode's end `final_info["success"]` says whether the
    supervisor's first verdict in it was success.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        model: Model | str,
        *,
        fields: FieldsFunction | None = None,
        fields_key: str = "fields",
        reward: str = "supervisor",
        corrective: bool = False,
        make_kwargs: dict | None = None,
        backend: str | None = None,
    ):
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; one of {', '.join(REWARDS)}")
        self.model = load_model(model) if isinstance(model, str) else model
        self.env_id = env_id
        self.envs = [gym.make(env_id, **(make_kwargs or {})) for _ in range(num_envs)]
        first = self.envs[0]
        check_action_space(self.model, first.action_space, f"environment {env_id!r}")
        self.num_envs = num_envs
        self.fields = fields
        self.fields_key = fields_key
        self.reward = reward
        self.corrective = corrective
        self.supervisor = Supervisor(self.model, num_envs, backend=backend)
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self.low = np.asarray(self.model.action_low, dtype=np.float64)
        self.high = np.asarray(self.model.action_high, dtype=np.float64)
        a = len(self.low)
        self.episode = np.full(num_envs, -1, dtype=np.int64)
        self.step_count = np.zeros(num_envs, dtype=np.int64)
        self.verdict = np.zeros(num_envs, dtype=np.int8)  # the episode's first verdict
        self.hint = np.zeros((num_envs, a), dtype=np.int8)
        self.correction = np.zeros((num_envs, a))
        self.corrected = np.zeros((num_envs, a), dtype=bool)
        self._obs = np.zeros(self.observation_space.shape, dtype=self.observation_space.dtype)

    @property
    def action_reach(self) -> tuple[np.ndarray, np.ndarray]:
        """All of the action space: a generic environment cannot tell what its controller
        executes in one tick (presets.py: the "reach" action range)."""
        space = self.single_action_space
        return np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)

    def _judge(self, rows: np.ndarray, fields: list[dict], reset: bool):
        names = fields[0].keys()
        batch = {}
        for name in names:
            try:
                batch[name] = np.stack([f[name] for f in fields])
            except (KeyError, ValueError):
                raise ValueError(
                    f"environment {self.env_id!r}: field {name!r} is not in every sample, or "
                    "not of one shape in all of them"
                ) from None
        whole = len(rows) == self.num_envs
        fb = self.supervisor.step(
            batch,
            self.step_count[rows],
            self.episode[rows],
            reset=np.full(len(rows), reset),
            env=None if whole else rows,
        )
        self.hint[rows], self.correction[rows] = fb.hint, fb.correction
        self.corrected[rows] = fb.corrected
        return fb

    def _sample(self, i: int, obs, info) -> dict:
        return sample_fields(self.envs[i], obs, info, self.fields, self.fields_key)

    def _reset_rows(self, rows, seed=None, options=None) -> None:
        fields = []
        for k, i in enumerate(rows):
            s = None if seed is None else seed + k
            obs, info = self.envs[i].reset(seed=s, options=options)
            self._obs[i] = obs
            fields.append(self._sample(i, obs, info))
        self.episode[rows] += 1
        self.step_count[rows] = 0
        self.verdict[rows] = 0
        return self._judge(rows, fields, reset=True)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        rows = np.arange(self.num_envs)
        fb = self._reset_rows(rows, seed, options)
        nothing = np.zeros((self.num_envs, len(self.low)))
        infos = self._infos(fb, nothing, nothing.astype(bool), np.zeros(self.num_envs))
        return self._obs.copy(), infos

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        space = self.single_action_space
        if self.corrective:
            executed = apply_correction(actions, self.corrected, self.correction, self.low,
                                        self.high)  # fmt: skip
            replaced = self.corrected.copy()
        else:
            executed = np.clip(actions, space.low, space.high)
            replaced = np.zeros_like(self.corrected)
        env_reward = np.zeros(self.num_envs)
        env_terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        fields = []
        for i, env in enumerate(self.envs):
            obs, r, term, trunc, info = env.step(executed[i].astype(space.dtype))
            self._obs[i] = obs
            env_reward[i], env_terminated[i], truncated[i] = r, term, trunc
            fields.append(self._sample(i, obs, info))
        self.step_count += 1
        fb = self._judge(np.arange(self.num_envs), fields, reset=False)
        first = self.verdict == 0
        self.verdict[first] = fb.terminate[first]
        if self.reward == "supervisor":
            reward = fb.reward.copy()
            terminated = env_terminated | (fb.terminate != 0)
        else:
            reward, terminated = env_reward, env_terminated
        truncated &= ~terminated
        infos = self._infos(fb, executed, replaced, env_reward)
        obs = self._obs.copy()
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            final_info = add_final_info(infos, obs, fb, done)
            final_info["success"] = self.verdict == 1  # the episode's first verdict
            final_info["failure"] = self.verdict == 2
            self._reset_rows(done)
            obs = self._obs.copy()
            # the corrective feedback for the next action is the new episode's
            infos["hint"][done] = self.hint[done]
            infos["correction"][done] = self.correction[done]
            infos["corrects"][done] = self.corrected[done]
        return obs, reward, terminated, truncated, infos

    def _infos(self, fb, executed, replaced, env_reward) -> dict[str, Any]:
        return {
            "hint": fb.hint.copy(),
            "correction": fb.correction.copy(),
            "corrects": fb.corrected.copy(),
            "executed_action": np.array(executed, dtype=np.float64),
            "action_corrected": np.array(replaced, dtype=bool),
            "has_reward": fb.has_reward.copy(),
            "success": fb.terminate == 1,
            "failure": fb.terminate == 2,
            "env_reward": np.asarray(env_reward, dtype=np.float64).copy(),
            "step": self.step_count.copy(),
            **({} if fb.shaping is None else {"shaping": np.array(fb.shaping, dtype=np.float64)}),
        }

    def close_extras(self, **kwargs):
        for env in self.envs:
            env.close()
