"""Soft actor-critic (Haarnoja et al. 2018) with twin critics and a learnt entropy coefficient,
acting in [-1, 1] action units (the training loop scales to the environment's bounds)."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as Fn

from .networks import ObsNorm, QNetwork, mlp
from .presets import SACConfig
from .terms import feedback_loss

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(torch.nn.Module):
    def __init__(self, n_obs: int, n_act: int):
        super().__init__()
        self.net = mlp(n_obs, 2 * n_act, out_gain=0.01)

    def forward(self, obs):
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs):
        """(tanh-squashed action, its log-probability, the deterministic action)."""
        mean, log_std = self(obs)
        std = log_std.exp()
        raw = mean + std * torch.randn_like(mean)
        action = torch.tanh(raw)
        logp = (-0.5 * ((raw - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - torch.log(1 - action.pow(2) + 1e-6).sum(-1)
        return action, logp, torch.tanh(mean)


class SAC:
    on_policy = False

    def __init__(self, n_obs: int, n_act: int, config: SACConfig, seed: int = 0):
        torch.manual_seed(seed)
        self.config = config
        self.norm = ObsNorm(n_obs)
        self.actor = Actor(n_obs, n_act)
        self.q1, self.q2 = QNetwork(n_obs, n_act), QNetwork(n_obs, n_act)
        self.q1_target, self.q2_target = QNetwork(n_obs, n_act), QNetwork(n_obs, n_act)
        self.q1_target.load_state_dict(self.q1.state_dict())
        self.q2_target.load_state_dict(self.q2.state_dict())
        self.log_alpha = torch.tensor(math.log(config.initial_alpha), requires_grad=True)
        self.target_entropy = -float(n_act)
        self.q_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=config.lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=config.lr)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        x = self.norm(torch.as_tensor(obs, dtype=torch.float32))
        if deterministic:  # no draw: evaluations leave the random stream of training alone
            return torch.tanh(self.actor(x)[0]).numpy()
        return self.actor.sample(x)[0].numpy()

    def observe(self, obs: np.ndarray) -> None:
        self.norm.update(torch.as_tensor(obs, dtype=torch.float32))

    def update(
        self, batch: dict, use_hints: bool = False, imitate: bool = False
    ) -> dict[str, float]:
        c = self.config
        obs, next_obs = self.norm(batch["obs"]), self.norm(batch["next_obs"])
        alpha = self.log_alpha.exp().detach()
        # ---- critics: the soft Bellman target with the smaller of the two target critics
        with torch.no_grad():
            next_action, next_logp, _ = self.actor.sample(next_obs)
            q_next = torch.min(
                self.q1_target(next_obs, next_action), self.q2_target(next_obs, next_action)
            )
            target = batch["reward"] + c.gamma * (1 - batch["done"]) * (q_next - alpha * next_logp)
        q_loss = Fn.mse_loss(self.q1(obs, batch["action"]), target) + Fn.mse_loss(
            self.q2(obs, batch["action"]), target
        )
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        # ---- actor: maximise Q minus the entropy cost, plus the mode's feedback terms
        action, logp, mean = self.actor.sample(obs)
        q = torch.min(self.q1(obs, action), self.q2(obs, action))
        actor_loss = (alpha * logp - q).mean()
        extra, terms = feedback_loss(mean, batch, c, use_hints, imitate)
        self.actor_opt.zero_grad()
        (actor_loss + extra).backward()
        self.actor_opt.step()
        # ---- entropy coefficient towards the target entropy
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        soft_update(self.q1, self.q1_target, c.tau)
        soft_update(self.q2, self.q2_target, c.tau)
        return {
            "q_loss": q_loss.item(),
            "actor_loss": actor_loss.item(),
            **terms,
            "alpha": alpha.item(),
            "q_gap": q_gap(
                lambda a: torch.min(self.q1(obs, a), self.q2(obs, a)), batch, mean.detach()
            ),  # fmt: skip
        }

    def state_dict(self) -> dict:
        return {
            "norm": self.norm.state_dict(),
            "actor": self.actor.state_dict(),
            "q1": self.q1.state_dict(),
            "q2": self.q2.state_dict(),
            "log_alpha": self.log_alpha.detach(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.norm.load_state_dict(state["norm"])
        self.actor.load_state_dict(state["actor"])
        self.q1.load_state_dict(state["q1"])
        self.q2.load_state_dict(state["q2"])
        self.q1_target.load_state_dict(state["q1"])
        self.q2_target.load_state_dict(state["q2"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])


@torch.no_grad()
def q_gap(q, batch: dict, policy_action: torch.Tensor) -> float | None:
    """On the batch's samples with a correction executed, the critic's mean Q of the executed
    action minus that of the policy's own deterministic action in the same state: positive
    where the critic has learnt that the correction was the better action (None: no such
    sample in the batch)."""
    rows = (batch["corrected"] > 0).any(-1)
    if not rows.any():
        return None
    return (q(batch["action"]) - q(policy_action))[rows].mean().item()


@torch.no_grad()
def soft_update(net: torch.nn.Module, target: torch.nn.Module, tau: float) -> None:
    for p, tp in zip(net.parameters(), target.parameters(), strict=True):
        tp.mul_(1 - tau).add_(tau * p)
