"""Stable-Baselines3 with the supervisor's corrections executed: a replay buffer that stores the
action the environment executed (`info["executed_action"]`, as `SupervisorWrapper(...,
corrective=True)` reports it) instead of the one the policy proposed, so that SAC, TD3 and
DDPG learn from the action that was taken (an action stored as proposed where a correction
replaced it credits the critic with a transition that never happened).

    from stable_baselines3 import SAC
    from cep_supervisor.policies.sb3 import ExecutedActionReplayBuffer

    env = SupervisorWrapper(gym.make("Reacher-v5"), "examples/reacher", corrective=True,
                            fields=reacher_fields.fields)
    SAC("MlpPolicy", env, replay_buffer_class=ExecutedActionReplayBuffer).learn(20_000)

Stable-Baselines3 is imported when the buffer is first asked for (`pip install
stable-baselines3`), not with this package.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ExecutedActionReplayBuffer"]  # noqa: F822 (made on first use: __getattr__)


def __getattr__(name: str):
    if name == "ExecutedActionReplayBuffer":
        cls = globals()[name] = _executed_action_buffer()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _executed_action_buffer():
    try:
        from stable_baselines3.common.buffers import ReplayBuffer
    except ImportError as exc:
        raise ImportError(
            f"ExecutedActionReplayBuffer needs Stable-Baselines3 (pip install stable-baselines3): "
            f"{exc}"
        ) from None

    class ExecutedActionReplayBuffer(ReplayBuffer):
        """SB3's replay buffer, storing for each environment the action its info says was
        executed, in the policy's [-1, 1] units (SB3's `scale_action` of a Box space);
        environments whose info has no `executed_action` keep the proposed one."""

        def add(self, obs, next_obs, action, reward, done, infos) -> None:
            action = np.array(action, dtype=np.float32, copy=True).reshape(self.n_envs, -1)
            low = np.asarray(self.action_space.low, dtype=np.float64)
            high = np.asarray(self.action_space.high, dtype=np.float64)
            for i, info in enumerate(infos):
                executed = info.get("executed_action")
                if executed is not None:
                    unit = 2.0 * (np.asarray(executed, dtype=np.float64) - low) / (high - low) - 1
                    action[i] = np.clip(unit, -1.0, 1.0)
            super().add(obs, next_obs, action, reward, done, infos)

    return ExecutedActionReplayBuffer
