"""Proximal policy optimisation (Schulman et al. 2017), clipped objective, generalised
advantage estimation, a Gaussian policy in [-1, 1] action units. With executed corrections the
rollout stores the executed action (paper 5.3), and the ratio is taken over the components the
agent chose: a component the supervisor replaced was not drawn from the policy (the supervisor
set it), so it has no place in the importance ratio.

Three details keep the ratio honest: the observation normaliser is frozen while a rollout is
collected and learnt from (the rollout's observations are folded into it after the update),
so the update sees the inputs the behaviour policy saw; a sampled action is returned unclamped
(the training loop clamps what it executes), so its log-probability is that of the sample, not
of the bound it would be clamped to; and the log-probabilities are kept per component, so that
the corrected ones can be left out. Taking a correction's log-probability under the behaviour
policy instead (as before) put a sample many standard deviations into the tail: as the policy
moved towards it its ratio could grow by orders of magnitude, and where its advantage was
negative the unclipped side of the objective pushed the policy away from the correction with a
weight that grew with the ratio (docs/results.md has the runs before and after)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .networks import ObsNorm, mlp
from .presets import PPOConfig
from .terms import feedback_loss

LOG_RATIO = 20.0  # |log pi_new(a) - log pi_old(a)| beyond this is as good as infinite


class PPO:
    on_policy = True

    def __init__(self, n_obs: int, n_act: int, config: PPOConfig, seed: int = 0):
        torch.manual_seed(seed)
        self.config = config
        self.norm = ObsNorm(n_obs)
        self.actor = mlp(n_obs, n_act, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((n_act,), -0.5))
        self.critic = mlp(n_obs, 1)
        self.opt = torch.optim.Adam(
            [*self.actor.parameters(), self.log_std, *self.critic.parameters()],
            lr=config.lr,
            eps=1e-5,
        )
        self.rng = np.random.default_rng(seed)
        self._seen: list[torch.Tensor] = []  # this rollout's observations, for the normaliser

    def _dist(self, x: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.actor(x), self.log_std.exp())

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        x = self.norm(torch.as_tensor(obs, dtype=torch.float32))
        if deterministic:
            return torch.clamp(self.actor(x), -1.0, 1.0).numpy()
        return self._dist(x).sample().numpy()  # unclamped: the training loop clamps

    @torch.no_grad()
    def log_prob_and_value(self, obs: np.ndarray, action: np.ndarray):
        """The behaviour policy's log-probability of each component of the action executed
        (K, n_act), and V(s)."""
        x = self.norm(torch.as_tensor(obs, dtype=torch.float32))
        a = torch.as_tensor(action, dtype=torch.float32)
        return self._dist(x).log_prob(a).numpy(), self.critic(x).squeeze(-1).numpy()

    @torch.no_grad()
    def value(self, obs: np.ndarray) -> np.ndarray:
        x = self.norm(torch.as_tensor(obs, dtype=torch.float32))
        return self.critic(x).squeeze(-1).numpy()

    def observe(self, obs: np.ndarray) -> None:
        """Kept for the normaliser, which takes them in after the next update."""
        self._seen.append(torch.as_tensor(obs, dtype=torch.float32))

    def update(
        self, rollout: dict, use_hints: bool = False, imitate: bool = False
    ) -> dict[str, float]:
        """rollout: obs (T, K, n), action (executed), logp (per component), value, reward,
        done (terminated), reset (the episode ended: terminated or truncated), final_value,
        hint, corrected (the components that were a correction executed), and last_value (K,)
        of the states after the rollout."""
        c = self.config
        adv, ret = gae(rollout, c.gamma, c.gae_lambda)
        flat = {k: torch.as_tensor(v.reshape(-1, *v.shape[2:]), dtype=torch.float32)
                for k, v in rollout.items() if k not in ("last_value",)}  # fmt: skip
        adv_t = torch.as_tensor(adv.reshape(-1), dtype=torch.float32)
        ret_t = torch.as_tensor(ret.reshape(-1), dtype=torch.float32)
        n = len(adv_t)
        stats = {"policy_loss": 0.0, "value_loss": 0.0}
        for _ in range(c.epochs):
            for idx in np.array_split(self.rng.permutation(n), max(1, n // c.minibatch)):
                x = self.norm(flat["obs"][idx])
                dist = self._dist(x)
                own = flat["corrected"][idx] == 0  # the components the agent chose
                log_ratio = dist.log_prob(flat["action"][idx]) - flat["logp"][idx]
                log_ratio = torch.where(own, log_ratio, 0.0)  # (not * own: inf * 0 is NaN)
                # bounded before exp: for a sample the behaviour policy found improbable, a
                # few epochs can move the log-probability far enough for exp to overflow to
                # inf, then NaN
                ratio = torch.clamp(log_ratio.sum(-1), -LOG_RATIO, LOG_RATIO).exp()
                a = adv_t[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                policy_loss = -torch.min(
                    ratio * a, torch.clamp(ratio, 1 - c.clip, 1 + c.clip) * a
                ).mean()
                value_loss = ((self.critic(x).squeeze(-1) - ret_t[idx]) ** 2).mean()
                loss = (
                    policy_loss
                    + c.value_coef * value_loss
                    - c.entropy * dist.entropy().sum(-1).mean()
                )
                batch = {k: flat[k][idx] for k in ("hint", "corrected", "action")}
                extra, terms = feedback_loss(dist.mean, batch, c, use_hints, imitate)
                loss = loss + extra
                self.opt.zero_grad()
                loss.backward()
                # each network's gradient clipped on its own: clipped together, the critic's
                # (its norm tracks the returns' scale: 50 to 300 on the HRI task) set the scale
                # and shrank the actor's step with it (docs/policies.md, PPO)
                actor_norm = nn.utils.clip_grad_norm_(
                    [*self.actor.parameters(), self.log_std], c.max_grad_norm
                )
                critic_norm = nn.utils.clip_grad_norm_(self.critic.parameters(), c.max_grad_norm)
                self.opt.step()
                stats["policy_loss"] = policy_loss.item()
                stats["value_loss"] = value_loss.item()
                stats["actor_grad"], stats["critic_grad"] = actor_norm.item(), critic_norm.item()
                stats.update(terms)
        if self._seen:
            self.norm.update(torch.cat(self._seen))
            self._seen = []
        return stats

    def state_dict(self) -> dict:
        return {
            "norm": self.norm.state_dict(),
            "actor": self.actor.state_dict(),
            "log_std": self.log_std.detach(),
            "critic": self.critic.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.norm.load_state_dict(state["norm"])
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        with torch.no_grad():
            self.log_std.copy_(state["log_std"])


def gae(rollout: dict, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns. Where an episode ended (`reset`), nothing bootstraps across:
    a terminated one from 0, a truncated one from the value of its last state (`final_value`,
    taken before the environment reset itself)."""
    reward, value = rollout["reward"], rollout["value"]
    done, reset, final_value = rollout["done"], rollout["reset"], rollout["final_value"]
    adv = np.zeros_like(reward)
    last = np.zeros_like(reward[0])
    next_value = rollout["last_value"]
    for t in reversed(range(len(reward))):
        bootstrap = np.where(reset[t], final_value[t], next_value)
        delta = reward[t] + gamma * (1.0 - done[t]) * bootstrap - value[t]
        last = delta + gamma * lam * (1.0 - reset[t]) * last
        adv[t] = last
        next_value = value[t]
    return adv, adv + value
