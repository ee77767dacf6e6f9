"""The supervisor around any Gymnasium environment that emits the model's fields, for users of
Stable-Baselines3, skrl or their own loops.

The wrapped environment puts the sample's fields in `info[fields_key]` (a mapping of field
name to value, as in a `cep/<env>/state` message) at `reset` and at every `step`. The wrapper
judges each sample with the engine in this process: the reward becomes the supervisor's
consolidated feedback, `terminated` its verdict (or the environment's own), and the info gains
`hint`, `correction`, `corrects` (for the next action) and `verdict`. With `corrective=True` it
also executes the corrections, as the HRI environment does, and `info["executed_action"]` is
the action executed: the one an agent must learn from. Stable-Baselines3 stores the action
its policy proposed, not the executed one, so with SB3 use the evaluative form (or a replay
buffer that reads `executed_action`); this package's own loop (`train.py`) stores it.

    env = SupervisorWrapper(MyRobotEnv(), "my_task.toml")
    model = stable_baselines3.SAC("MlpPolicy", env).learn(10_000)
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from cep_supervisor.engine import Supervisor
from cep_supervisor.engine.feedback import TERMINATE_NAMES, apply_correction
from cep_supervisor.lang import Model, load_model


class SupervisorWrapper(gym.Wrapper):
    def __init__(
        self,
        env: gym.Env,
        model: Model | str,
        *,
        corrective: bool = False,
        fields_key: str = "fields",
    ):
        super().__init__(env)
        self.model = load_model(model) if isinstance(model, str) else model
        self.supervisor = Supervisor(self.model)
        self.corrective = corrective
        self.fields_key = fields_key
        self.low = np.asarray(self.model.action_low, dtype=np.float64)
        self.high = np.asarray(self.model.action_high, dtype=np.float64)
        self._episode = -1
        self._step = 0
        self._feedback = None

    def _judge(self, info: dict, reset: bool):
        fields = info.get(self.fields_key)
        if fields is None:
            raise KeyError(
                f"the wrapped environment gave no info[{self.fields_key!r}] with the model's "
                f"fields ({', '.join(self.model.fields or [])})"
            )
        batch = {k: np.asarray(v, dtype=np.float64)[None] for k, v in fields.items()}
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
        return fb, info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._episode += 1
        self._step = 0
        _, info = self._judge(info, reset=True)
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
        fb, info = self._judge(info, reset=False)
        info["executed_action"] = executed
        return obs, float(fb.reward[0]), bool(terminated or fb.terminate[0]), truncated, info
