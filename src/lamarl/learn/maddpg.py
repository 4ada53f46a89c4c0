"""MADDPG for a homogeneous swarm with the LAMARL actor objective, as one readable update.

All robots share one actor and one local critic ``Q(o_i, a_i)``. The update reads top to bottom:
sample -> target Q -> critic loss -> actor loss ``-Q + alpha ||a - a_prior||^2`` -> soft target update.
Variants are parameters: ``alpha = 0`` is the no-prior ablation and MDR; ``prior_mask`` reproduces the
authors' rule that skips rows whose prior is ~0 (docs/authors_code.md#training).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from lamarl.learn.buffer import Batch
from lamarl.learn.networks import Actor, Critic


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``theta' <- (1 - tau) theta' + tau theta``."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)


@dataclass
class UpdateStats:
    critic_loss: float
    actor_loss: float
    q_mean: float
    prior_loss: float


class MADDPG:
    """Shared-parameter MADDPG with the prior-policy regulariser."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int = 2,
        *,
        hidden: int = 180,
        layers: int = 3,
        action_scale: float = 1.0,
        lr_actor: float = 1e-4,
        lr_critic: float = 1e-3,
        gamma: float = 0.99,
        tau: float = 0.01,
        alpha: float = 0.0,
        prior_mask: bool = False,
        precision: str = "fp32",
        obs_ranges=None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.device = torch.device(device)
        self.actor = Actor(obs_dim, act_dim, hidden, layers, action_scale, obs_ranges).to(self.device)
        self.critic = Critic(obs_dim, act_dim, hidden, layers, obs_ranges).to(self.device)
        self.target_actor = copy.deepcopy(self.actor)
        self.target_critic = copy.deepcopy(self.critic)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr_actor)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr_critic)
        self.gamma, self.tau, self.alpha, self.prior_mask = gamma, tau, alpha, prior_mask
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        # bf16: matmuls under autocast (weights, optimiser state and losses stay fp32); ~1.6x faster
        # updates on CPUs with AVX512-BF16 / AMX, at the cost of bit-compatibility with fp32 runs
        self.precision = precision

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def update(self, batch: Batch) -> UpdateStats:
        # critic: y = r + gamma (1 - done) Q'(s', mu'(s'))
        with torch.no_grad(), self._autocast():
            next_q = self.target_critic(batch.next_obs, self.target_actor(batch.next_obs)).float()
            target = batch.reward + self.gamma * (1.0 - batch.done) * next_q
        with self._autocast():
            q_taken = self.critic(batch.obs, batch.act).float()
        critic_loss = nn.functional.mse_loss(q_taken, target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # actor: maximise Q - alpha ||a - a_prior||^2, with the freshly updated critic
        self.critic.requires_grad_(False)  # the actor step needs dQ/da only, not critic weight gradients
        with self._autocast():
            action = self.actor(batch.obs).float()
            q = self.critic(batch.obs, action).float()
        prior_loss = torch.zeros((), device=self.device)
        if self.alpha > 0:
            sq = (action - batch.prior).pow(2).sum(-1)
            if self.prior_mask:  # authors: ignore rows whose prior is ~0 in both components
                keep = (batch.prior.abs() >= 1e-2).any(-1)
                prior_loss = sq[keep].mean() if keep.any() else prior_loss
            else:
                prior_loss = sq.mean()
        actor_loss = -q.mean() + self.alpha * prior_loss
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)

        soft_update(self.target_critic, self.critic, self.tau)
        soft_update(self.target_actor, self.actor, self.tau)
        return UpdateStats(critic_loss.item(), actor_loss.item(), q.mean().item(), prior_loss.item())

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target_actor": self.target_actor.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.target_critic.load_state_dict(state["target_critic"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
