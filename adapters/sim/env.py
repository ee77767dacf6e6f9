"""Gymnasium environments of the HRI disassembly task with the supervisor in the loop.

`HriDisassemblyEnv` is one environment (`gymnasium.make("cep_supervisor/HriDisassembly-v0")`),
`HriDisassemblyVectorEnv` N of them judged in one supervisor batch per tick
(`gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`). Both run on `Supervised`.

- reward: the supervisor's consolidated evaluative feedback (0 where nothing fired);
- terminated: the supervisor's verdict (a `terminate = "success" | "failure"` condition fired),
  in `info["verdict"]`; truncated: `max_steps` ticks passed without a verdict;
- a robot safety stop (over the compliance link, whose physics reports `stopped`) is a
  failure: terminated, verdict "failure", `info["safety_stop"]`, and the tick's reward the
  model's most negative failure penalty (or the supervisor's own where that is lower), so a
  stop is never the cheapest way out of an episode (docs/iiwa.md);
- `info["hint"]`, `info["correction"]`, `info["corrects"]` (the components a correction
  replaces): the corrective feedback for the *next* action (docs/language.md; after an
  autoreset, the new episode's); with `corrective=True` the environment executes it: each
  corrected component of the agent's next action is replaced, and `info["executed_action"]` is
  the action executed, the one an agent should learn from.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cep_supervisor.engine.feedback import TERMINATE_NAMES, apply_correction
from cep_supervisor.lang import Model, load_model

from ..vector_info import add_final_info
from .supervision import InProcessSupervisor
from .task import OBS, OBSERVATION_SIZE, HriTask, SkeletonFeed, TaskConfig


class Supervised:
    """N task environments and the supervisor that judges them, with the corrective feedback
    carried from one tick to the next action."""

    def __init__(
        self,
        n_envs: int,
        *,
        model: Model | str = "hri_disassembly",
        supervisor=None,
        corrective: bool = False,
        config: TaskConfig | None = None,
        skeleton_feed: SkeletonFeed | None = None,
        physics=None,
        backend: str | None = None,
    ):
        """backend: the in-process engine's executor (auto | numpy | compiled)."""
        self.model = load_model(model) if isinstance(model, str) else model
        self.task = HriTask(n_envs, config, skeleton_feed, physics)
        self.supervisor = supervisor or InProcessSupervisor(self.model, n_envs, backend)
        self.corrective = corrective
        self.stop_penalty = stop_penalty(self.model)
        self.stopped = np.zeros(n_envs, dtype=bool)  # a safety stop ended this tick's episode
        self.low = np.asarray(self.model.action_low, dtype=np.float64)
        self.high = np.asarray(self.model.action_high, dtype=np.float64)
        a = len(self.low)
        self.hint = np.zeros((n_envs, a), dtype=np.int8)
        self.correction = np.zeros((n_envs, a))
        self.corrected = np.zeros((n_envs, a), dtype=bool)

    @property
    def n(self) -> int:
        return self.task.n

    def reset(self, rows, rng: np.random.Generator, scenario=None):
        """Start new episodes in `rows` and judge their first samples."""
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        self.task.reset(rows, rng, scenario)
        self.stopped[rows] = False
        fb = self.supervisor.judge(self.task, None if len(rows) == self.n else rows, reset=True)
        self._keep(fb, rows)
        return fb

    def step(self, action: np.ndarray):
        """Execute the actions (N, A), corrected if asked to. Returns the executed actions, the
        mask of the components the correction replaced, and the feedback."""
        action = np.asarray(action, dtype=np.float64).reshape(self.n, -1)
        if self.corrective:
            executed = apply_correction(
                action, self.corrected, self.correction, self.low, self.high
            )
            replaced = self.corrected.copy()
        else:
            executed = np.minimum(np.maximum(action, self.low), self.high)
            replaced = np.zeros_like(self.corrected)
        self.task.step(executed)
        fb = self._safety_stops(self.supervisor.judge(self.task, None, reset=False))
        self._keep(fb, slice(None))
        return executed, replaced, fb

    def _safety_stops(self, fb):
        """A robot whose safety stopped it (the physics' `stopped`; only a robot link has one)
        fails its episode: the verdict is a failure whatever the supervisor said of the tick,
        and the reward the model's most negative failure penalty, or the supervisor's own
        where that is lower."""
        stopped = getattr(self.task.physics, "stopped", None)
        self.stopped = np.zeros(self.n, dtype=bool) if stopped is None else stopped.copy()
        if not self.stopped.any():
            return fb
        s = self.stopped
        reward = np.asarray(fb.reward, dtype=np.float64).copy()
        has_reward = np.asarray(fb.has_reward, dtype=bool).copy()
        reward[s] = np.minimum(np.where(has_reward[s], reward[s], 0.0), self.stop_penalty)
        has_reward[s] = True
        terminate = np.asarray(fb.terminate, dtype=np.int8).copy()
        terminate[s] = TERMINATE_NAMES.index("failure")
        fb.reward, fb.has_reward, fb.terminate = reward, has_reward, terminate
        return fb

    def _keep(self, fb, rows) -> None:
        self.hint[rows] = fb.hint
        self.correction[rows] = fb.correction
        self.corrected[rows] = fb.corrected

    def action_reach(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high): the part of the action space the controller executes in one tick, the
        action bounds clipped to the physics' `reach` (all of it for a physics whose reach is
        None: one that cannot tell)."""
        reach = self.task.physics.reach
        if reach is None:
            return self.low.copy(), self.high.copy()
        return np.maximum(self.low, -reach), np.minimum(self.high, reach)

    def truncated(self, terminated: np.ndarray) -> np.ndarray:
        return (self.task.step_count >= self.task.config.max_steps) & ~terminated

    def close(self) -> None:
        self.supervisor.close()
        for part in (self.task.skeleton_feed, self.task.physics):
            close = getattr(part, "close", None)  # a feed or a robot link over the network
            if close is not None:
                close()


def stop_penalty(model: Model) -> float:
    """The reward of a tick on which the robot's safety stopped it: the most negative penalty
    among the model's `terminate = "failure"` conditions (of any condition, in a model without
    one; 0 in a model without penalties). Graded penalties, whose value is known only on the
    ticks they fire, are left out."""
    conditions = [
        c for sol in model.solutions for c in sol.conditions if isinstance(c.penalty, float)
    ]
    failing = [c.penalty for c in conditions if c.terminate == "failure"]
    every = failing or [c.penalty for c in conditions]
    return float(min(every)) if every else 0.0


def _observation_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Generous finite bounds per component of the observation (metres, newtons, fractions)."""
    high = np.empty(OBSERVATION_SIZE, dtype=np.float32)
    high[OBS["tcp"]] = high[OBS["tcp_prev"]] = 2.0
    high[OBS["force"]] = 1000.0
    high[OBS["keypoints"]] = 5.0
    high[OBS["target"]] = 2.0
    high[62:] = 1.0
    low = -high
    low[62:] = 0.0  # t_ep, progress, hri_mode
    return low, high


def _spaces(model: Model):
    obs = gym.spaces.Box(*_observation_bounds(), dtype=np.float32)
    act = gym.spaces.Box(
        np.asarray(model.action_low, dtype=np.float32),
        np.asarray(model.action_high, dtype=np.float32),
        dtype=np.float32,
    )
    return obs, act


class HriDisassemblyEnv(gym.Env):
    """One environment. `reset(options={"scenario": name})` fixes the episode's scenario (see
    `worker.SCENARIOS`); otherwise it is drawn (`TaskConfig.worker`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, *, render_mode: str | None = None, **options):
        """options: those of `Supervised` (model, supervisor, corrective, config,
        skeleton_feed, physics)."""
        self.core = Supervised(1, **options)
        self.observation_space, self.action_space = _spaces(self.core.model)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata}")
        self.render_mode = render_mode
        self._renderer = None

    @property
    def task(self) -> HriTask:
        return self.core.task

    @property
    def action_reach(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of one environment's action that the controller executes in a tick."""
        return self.core.action_reach()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        fb = self.core.reset(0, self.np_random, (options or {}).get("scenario"))
        nothing = np.zeros_like(self.core.correction[0])
        return self.task.observation()[0], self._info(fb, nothing, nothing.astype(bool))

    def step(self, action):
        executed, replaced, fb = self.core.step(action)
        terminated = fb.terminate != 0
        truncated = self.core.truncated(terminated)
        info = self._info(fb, executed[0], replaced[0])
        return (
            self.task.observation()[0],
            float(fb.reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            info,
        )

    def _info(self, fb, executed, replaced) -> dict[str, Any]:
        return {
            "hint": fb.hint[0].copy(),
            "correction": fb.correction[0].copy(),
            "corrects": fb.corrected[0].copy(),
            "executed_action": executed.copy(),
            "action_corrected": replaced.copy(),
            "has_reward": bool(fb.has_reward[0]),
            "verdict": TERMINATE_NAMES[int(fb.terminate[0])],
            "safety_stop": bool(self.core.stopped[0]),
            "fired": fb.fired(0),
            "progress": float(self.task.physics.progress[0]),
        }

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        physics = self.task.physics
        physics.place_worker(self.task.worker.position, self.task.worker.yaw)
        mujoco.mj_kinematics(physics.models[0], physics.datas[0])  # draw it where it is now
        if self._renderer is None:
            self._renderer = mujoco.Renderer(physics.models[0], 480, 640)
        self._renderer.update_scene(physics.datas[0])
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.core.close()


class HriDisassemblyVectorEnv(VectorEnv):
    """N environments stepped together and judged in one supervisor batch per tick.

    Autoreset is SAME_STEP: an environment that terminates or truncates is reset within the
    same `step`; its last observation and info are in `info["final_obs"]` and
    `info["final_info"]` (masks `_final_obs`, `_final_info`), as in Gymnasium's own vector
    environments in that mode; `final_info["fired"]` holds the conditions of its last tick.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, *, scenario=None, **options):
        """scenario: fixed for every episode (default: drawn); options: those of
        `Supervised`."""
        self.core = Supervised(num_envs, **options)
        self.num_envs = num_envs
        self.scenario = scenario
        self._scenario = scenario  # the last reset's, which the autoresets keep
        self.single_observation_space, self.single_action_space = _spaces(self.core.model)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None

    @property
    def task(self) -> HriTask:
        return self.core.task

    @property
    def action_reach(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of one environment's action that the controller executes in a tick."""
        return self.core.action_reach()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        # a scenario given here holds for the episodes that follow too (the autoresets)
        self._scenario = (options or {}).get("scenario", self.scenario)
        fb = self.core.reset(np.arange(self.num_envs), self.np_random, self._scenario)
        return self.task.observation(), self._infos(fb, np.zeros((self.num_envs, 2)), None)

    def step(self, actions):
        executed, replaced, fb = self.core.step(actions)
        terminated = fb.terminate != 0
        truncated = self.core.truncated(terminated)
        obs = self.task.observation()
        reward = fb.reward.copy()
        infos = self._infos(fb, executed, replaced)
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            add_final_info(infos, obs, fb, done)
            self.core.reset(done, self.np_random, self._scenario)
            obs = self.task.observation()
            # the corrective feedback for the next action is the new episode's
            for key, value in (("hint", self.core.hint), ("correction", self.core.correction)):
                infos[key][done] = value[done]
            infos["corrects"][done] = self.core.corrected[done]
        return obs, reward, terminated, truncated, infos

    def _infos(self, fb, executed, replaced) -> dict[str, Any]:
        return {
            "hint": fb.hint.copy(),
            "correction": fb.correction.copy(),
            "corrects": fb.corrected.copy(),  # the components the correction would replace
            "executed_action": executed.copy(),
            "action_corrected": (
                np.zeros_like(self.core.corrected) if replaced is None else replaced.copy()
            ),
            "has_reward": fb.has_reward.copy(),
            "success": fb.terminate == 1,
            "failure": fb.terminate == 2,
            "safety_stop": self.core.stopped.copy(),  # a failure, by the robot's safety stop
            "step": self.task.step_count.copy(),
        }

    def close_extras(self, **kwargs):
        self.core.close()
