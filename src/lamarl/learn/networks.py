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


def _observation_divisor(module: nn.Module, obs_dim: int, obs_ranges) -> None:
    """Register ``obs_ranges`` (one positive number per observation component) as a buffer the network divides
    its input by; ``None`` registers nothing, so the state dicts of unnormalised networks keep their keys."""
    module.normalised = obs_ranges is not None
    if obs_ranges is None:
        return
    ranges = torch.as_tensor(obs_ranges, dtype=torch.float32).flatten()
    if ranges.numel() != obs_dim or not bool(torch.all(torch.isfinite(ranges) & (ranges > 0))):
        raise ValueError(f"obs_ranges must be {obs_dim} finite positive numbers, got {ranges.numel()}")
    module.register_buffer("obs_ranges", ranges)


class Actor(nn.Module):
    """Shared decentralised policy ``mu(o_i) -> a_i`` in [-scale, scale]^2 (one network for every robot).

    ``scale`` (default 1: the task's whole [-1, 1] N force range, as in the paper) multiplies the tanh; it is
    a setting, not a weight, so a policy file carries it in its header. ``obs_ranges`` (optional) divides the
    observation first, so that metres and metres per second reach the first layer as numbers of order 1."""

    def __init__(
        self, obs_dim: int, act_dim: int = 2, hidden: int = 180, layers: int = 3, scale: float = 1.0, obs_ranges=None
    ) -> None:
        super().__init__()
        if not 0 < scale <= 1:
            raise ValueError(f"the actor's output scale must be in (0, 1], got {scale}")
        self.obs_dim, self.act_dim, self.scale = obs_dim, act_dim, float(scale)
        _observation_divisor(self, obs_dim, obs_ranges)
        self.net = mlp(obs_dim, act_dim, hidden, layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.normalised:
            obs = obs / self.obs_ranges
        return self.scale * torch.tanh(self.net(obs))


class Critic(nn.Module):
    """Local critic ``Q(o_i, a_i)``: the paper's change to MADDPG so that it scales to large swarms."""

    def __init__(self, obs_dim: int, act_dim: int = 2, hidden: int = 180, layers: int = 3, obs_ranges=None) -> None:
        super().__init__()
        _observation_divisor(self, obs_dim, obs_ranges)
        self.net = mlp(obs_dim + act_dim, 1, hidden, layers)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        if self.normalised:
            obs = obs / self.obs_ranges
        return self.net(torch.cat([obs, act], -1)).squeeze(-1)
