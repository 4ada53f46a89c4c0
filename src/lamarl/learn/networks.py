"""Actor and critic MLPs as in the paper: 3 hidden layers of 180, Leaky-ReLU, tanh on the actor only."""

from __future__ import annotations

import torch
from torch import nn


def mlp(n_in: int, n_out: int, hidden: int = 180, layers: int = 3) -> nn.Sequential:
    """``layers`` hidden Linear + LeakyReLU blocks of width ``hidden``, then a linear output."""
    blocks: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        blocks += [nn.Linear(width, hidden), nn.LeakyReLU()]
        width = hidden
    blocks.append(nn.Linear(width, n_out))
    return nn.Sequential(*blocks)


class Actor(nn.Module):
    """Shared decentralised policy ``mu(o_i) -> a_i`` in [-scale, scale]^2 (one network for every robot).

    ``scale`` (default 1: the task's whole [-1, 1] N force range, as in the paper) multiplies the tanh; it is
    a setting, not a weight, so a policy file carries it in its header."""

    def __init__(self, obs_dim: int, act_dim: int = 2, hidden: int = 180, layers: int = 3, scale: float = 1.0) -> None:
        super().__init__()
        if not 0 < scale <= 1:
            raise ValueError(f"the actor's output scale must be in (0, 1], got {scale}")
        self.obs_dim, self.act_dim, self.scale = obs_dim, act_dim, float(scale)
        self.net = mlp(obs_dim, act_dim, hidden, layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.scale * torch.tanh(self.net(obs))


class Critic(nn.Module):
    """Local critic ``Q(o_i, a_i)``: the paper's change to MADDPG so that it scales to large swarms."""

    def __init__(self, obs_dim: int, act_dim: int = 2, hidden: int = 180, layers: int = 3) -> None:
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden, layers)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], -1)).squeeze(-1)
