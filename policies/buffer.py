"""The replay buffer of the off-policy agents: what was executed (the corrected action where a
correction was executed, in [-1, 1] action units), the hint the supervisor had given for
that action, and which of its components were a correction executed."""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    def __init__(self, capacity: int, n_obs: int, n_act: int, rng: np.random.Generator):
        self.capacity = capacity
        self.rng = rng
        self.obs = np.zeros((capacity, n_obs), dtype=np.float32)
        self.next_obs = np.zeros((capacity, n_obs), dtype=np.float32)
        self.action = np.zeros((capacity, n_act), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.done = np.zeros(capacity, dtype=np.float32)  # terminated (not truncated)
        self.hint = np.zeros((capacity, n_act), dtype=np.float32)
        self.corrected = np.zeros((capacity, n_act), dtype=np.float32)  # 1: a correction
        self.size = 0
        self._next = 0

    def add(self, obs, action, reward, next_obs, done, hint, corrected) -> None:
        """A batch of K transitions (one per environment)."""
        k = len(obs)
        idx = (self._next + np.arange(k)) % self.capacity
        self.obs[idx], self.next_obs[idx] = obs, next_obs
        self.action[idx], self.reward[idx] = action, reward
        self.done[idx], self.hint[idx] = done, hint
        self.corrected[idx] = corrected
        self._next = int((self._next + k) % self.capacity)
        self.size = min(self.size + k, self.capacity)

    def sample(self, batch: int) -> dict[str, torch.Tensor]:
        idx = self.rng.integers(0, self.size, size=batch)
        return {
            name: torch.as_tensor(getattr(self, name)[idx])
            for name in ("obs", "next_obs", "action", "reward", "done", "hint", "corrected")
        }
