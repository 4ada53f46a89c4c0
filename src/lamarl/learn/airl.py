"""AIRL (Fu et al. 2018): a discriminator whose logit is a reward, learned from expert demonstrations.

``D(s, a, s') = exp(f) / (exp(f) + pi(a|s))`` with ``f(s, a, s') = g(s, a) + gamma (1 - done) h(s') - h(s)``,
so the discriminator's logit is ``f - log pi``. It is trained by binary cross-entropy, expert rows = 1 and
policy rows = 0, and the policy is trained by the same MADDPG as LAMARL (shared actor and critic, no prior)
on the reward ``log D - log(1 - D) = f - log pi`` recomputed from the current discriminator at sampling time.

Choices (docs/authors_code.md, "AIRL"):

* **State-action form** ``g(s, a)``, as the authors' code uses. The state-only ``g(s)`` recovers a reward
  that transfers across dynamics; we never transfer it, and with ``g(s)`` alone the reward could not tell
  the expert's *action* at a state from another, which is what imitation needs here.
* **The reward keeps the ``- log pi`` term** (Fu et al.'s ``log D - log(1 - D)``); the authors' code drops
  it and trains on ``f``. ``log pi`` is the exploration density stored with the row at rollout (Gaussian
  noise at the current std, ``-2 log 2`` for a uniform random step); the expert's is 0, as in their code.
* Networks as the paper states: 4 hidden layers of 180, LeakyReLU; Adam 1e-3; 3072 expert rows per update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from lamarl.learn.networks import mlp


def uniform_log_pi(scale: float = 1.0) -> float:
    """Log-density of one uniform random action in [-scale, scale]^2 (the epsilon-random swarm's)."""
    return -2.0 * math.log(2.0 * scale)


def gaussian_log_pi(noise: torch.Tensor, sigma: float) -> torch.Tensor:
    """``log N(noise; 0, sigma^2 I)`` over the last axis (2 action components); 0 without exploration."""
    if sigma <= 0:
        return torch.zeros(noise.shape[:-1], device=noise.device)
    d = noise.shape[-1]
    return -noise.pow(2).sum(-1) / (2 * sigma**2) - d * math.log(sigma * math.sqrt(2 * math.pi))


@dataclass
class DiscriminatorStats:
    loss: float
    accuracy_policy: float  # share of policy rows classified as policy (logit < 0)
    accuracy_expert: float  # share of expert rows classified as expert (logit > 0)


class Discriminator(nn.Module):
    """``g(s, a)`` and the shaping term ``h(s)`` (one ``h`` for s and s'), with their optimiser."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int = 2,
        *,
        hidden: int = 180,
        layers: int = 4,
        gamma: float = 0.95,
        lr: float = 1e-3,
    ) -> None:
        super().__init__()
        self.g = mlp(obs_dim + act_dim, 1, hidden, layers)
        self.h = mlp(obs_dim, 1, hidden, layers)
        self.gamma = gamma
        self.optimizer = torch.optim.Adam(self.parameters(), lr=lr)

    def f(self, obs, act, next_obs, done) -> torch.Tensor:
        """``g(s, a) + gamma (1 - done) h(s') - h(s)``, shape ``[B]``."""
        g = self.g(torch.cat([obs, act], -1)).squeeze(-1)
        return g + self.gamma * (1.0 - done) * self.h(next_obs).squeeze(-1) - self.h(obs).squeeze(-1)

    def logit(self, obs, act, next_obs, done, log_pi) -> torch.Tensor:
        """``log D - log(1 - D) = f - log pi``."""
        return self.f(obs, act, next_obs, done) - log_pi

    @torch.no_grad()
    def reward(self, obs, act, next_obs, done, log_pi) -> torch.Tensor:
        """The policy's reward: the logit under the current discriminator, no gradient."""
        return self.logit(obs, act, next_obs, done, log_pi)

    def update(self, policy, expert) -> DiscriminatorStats:
        """One step of binary cross-entropy: ``policy`` and ``expert`` are ``(obs, act, next_obs, done, log_pi)``."""
        logits_policy = self.logit(*policy)
        logits_expert = self.logit(*expert)
        loss = nn.functional.softplus(logits_policy).mean() + nn.functional.softplus(-logits_expert).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return DiscriminatorStats(
            loss.item(), (logits_policy < 0).float().mean().item(), (logits_expert > 0).float().mean().item()
        )

    def checkpoint(self) -> dict:
        return {"networks": self.state_dict(), "optimizer": self.optimizer.state_dict()}

    def restore(self, state: dict) -> None:
        self.load_state_dict(state["networks"])
        self.optimizer.load_state_dict(state["optimizer"])
