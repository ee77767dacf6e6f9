"""The networks of all three agents: two hidden layers of 128 and 64 units (paper 5.4), and a
running normaliser of observations."""

from __future__ import annotations

import torch
from torch import nn

HIDDEN = (128, 64)


def mlp(n_in: int, n_out: int, hidden=HIDDEN, out_gain: float = 1.0) -> nn.Sequential:
    layers, last = [], n_in
    for h in hidden:
        layers += [nn.Linear(last, h), nn.ReLU()]
        last = h
    head = nn.Linear(last, n_out)
    nn.init.orthogonal_(head.weight, out_gain)
    nn.init.zeros_(head.bias)
    return nn.Sequential(*layers, head)


class QNetwork(nn.Module):
    """Q(s, a), actions in [-1, 1]."""

    def __init__(self, n_obs: int, n_act: int):
        super().__init__()
        self.net = mlp(n_obs + n_act, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


class ObsNorm(nn.Module):
    """Running mean and variance of the observations (kept in checkpoints); normalises and
    clips to +-10."""

    def __init__(self, n_obs: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_obs))
        self.register_buffer("var", torch.ones(n_obs))
        self.register_buffer("count", torch.tensor(1e-4))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean += delta * n / total
        self.var = (
            self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        ) / total
        self.count = total

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp((x - self.mean) / torch.sqrt(self.var + 1e-8), -10.0, 10.0)
