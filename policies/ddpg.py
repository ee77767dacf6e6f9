"""Deep deterministic policy gradient (Lillicrap et al. 2016) with Ornstein-Uhlenbeck
exploration noise (the paper's theta 0.15, sigma 0.2, base scale 0.1), in [-1, 1] action
units."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as Fn

from .networks import ObsNorm, QNetwork, mlp
from .presets import DDPGConfig
from .sac import q_gap, soft_update
from .terms import feedback_loss


class OUNoise:
    """One Ornstein-Uhlenbeck process per environment and action component."""

    def __init__(self, shape, theta: float, sigma: float, scale: float, rng):
        self.theta, self.sigma, self.scale, self.rng = theta, sigma, scale, rng
        self.state = np.zeros(shape)

    def __call__(self) -> np.ndarray:
        self.state += -self.theta * self.state + self.sigma * self.rng.normal(size=self.state.shape)
        return self.scale * self.state

    def reset(self, rows) -> None:
        self.state[rows] = 0.0


class DDPG:
    on_policy = False

    def __init__(self, n_obs: int, n_act: int, config: DDPGConfig, seed: int = 0, n_envs=1):
        torch.manual_seed(seed)
        self.config = config
        self.norm = ObsNorm(n_obs)
        self.actor = mlp(n_obs, n_act, out_gain=0.01)
        self.actor_target = mlp(n_obs, n_act)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.q, self.q_target = QNetwork(n_obs, n_act), QNetwork(n_obs, n_act)
        self.q_target.load_state_dict(self.q.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.lr)
        self.q_opt = torch.optim.Adam(self.q.parameters(), lr=config.lr)
        self.noise = OUNoise(
            (n_envs, n_act),
            config.ou_theta,
            config.ou_sigma,
            config.noise_scale,
            np.random.default_rng(seed),
        )

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        x = self.norm(torch.as_tensor(obs, dtype=torch.float32))
        action = torch.tanh(self.actor(x)).numpy()
        if deterministic:
            return action
        return np.clip(action + self.noise()[: len(action)], -1.0, 1.0)

    def observe(self, obs: np.ndarray) -> None:
        self.norm.update(torch.as_tensor(obs, dtype=torch.float32))

    def episodes_ended(self, rows) -> None:
        """A new episode starts its exploration noise from zero."""
        self.noise.reset(rows)

    def update(
        self, batch: dict, use_hints: bool = False, imitate: bool = False
    ) -> dict[str, float]:
        c = self.config
        obs, next_obs = self.norm(batch["obs"]), self.norm(batch["next_obs"])
        with torch.no_grad():
            next_q = self.q_target(next_obs, torch.tanh(self.actor_target(next_obs)))
            target = batch["reward"] + c.gamma * (1 - batch["done"]) * next_q
        q_loss = Fn.mse_loss(self.q(obs, batch["action"]), target)
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        action = torch.tanh(self.actor(obs))
        actor_loss = -self.q(obs, action).mean()
        extra, terms = feedback_loss(action, batch, c, use_hints, imitate)
        self.actor_opt.zero_grad()
        (actor_loss + extra).backward()
        self.actor_opt.step()
        soft_update(self.q, self.q_target, c.tau)
        soft_update(self.actor, self.actor_target, c.tau)
        return {
            "q_loss": q_loss.item(),
            "actor_loss": actor_loss.item(),
            **terms,
            "q_gap": q_gap(lambda a: self.q(obs, a), batch, action.detach()),
        }

    def state_dict(self) -> dict:
        return {
            "norm": self.norm.state_dict(),
            "actor": self.actor.state_dict(),
            "q": self.q.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.norm.load_state_dict(state["norm"])
        self.actor.load_state_dict(state["actor"])
        self.actor_target.load_state_dict(state["actor"])
        self.q.load_state_dict(state["q"])
        self.q_target.load_state_dict(state["q"])
