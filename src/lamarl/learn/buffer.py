"""Replay buffer of robot transitions: one row = one robot at one step (parameter sharing).

Rows are sampled uniformly from the filled part. The authors' sampler differs (docs/authors_code.md#replay-buffer): it
draws from a fixed window of slots that ignores how much is filled, so early batches are mostly
never-written zero rows, and slots are weighted triangularly. We do not reproduce that.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class Batch(NamedTuple):
    obs: torch.Tensor  # [B, obs_dim]
    act: torch.Tensor  # [B, 2]
    prior: torch.Tensor  # [B, 2] prior action a_prior(o) stored with the transition
    reward: torch.Tensor  # [B]
    next_obs: torch.Tensor  # [B, obs_dim]
    done: torch.Tensor  # [B]
    log_pi: torch.Tensor | None = None  # [B] log-density of the exploration that chose act (AIRL)


class ReplayBuffer:
    """Circular buffer of ``capacity`` rows on ``device``."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int = 2, device: str | torch.device = "cpu") -> None:
        self.capacity = int(capacity)
        self.device = torch.device(device)
        f = dict(dtype=torch.float32, device=self.device)
        self.obs = torch.zeros(self.capacity, obs_dim, **f)
        self.next_obs = torch.zeros(self.capacity, obs_dim, **f)
        self.act = torch.zeros(self.capacity, act_dim, **f)
        self.prior = torch.zeros(self.capacity, act_dim, **f)
        self.reward = torch.zeros(self.capacity, **f)
        self.done = torch.zeros(self.capacity, **f)
        self.log_pi = torch.zeros(self.capacity, **f)
        self.cursor = 0
        self.filled = 0

    def __len__(self) -> int:
        return self.filled

    def push(self, obs, act, prior, reward, next_obs, done, log_pi=None) -> None:
        """Add rows: tensors ``[R, ...]`` (flatten envs x robots before calling); without ``log_pi`` (every
        method but AIRL) that column is not written and stays 0."""
        n = obs.shape[0]
        if n > self.capacity:
            raise ValueError(f"pushing {n} rows into a buffer of {self.capacity}")
        idx = (torch.arange(n, device=self.device) + self.cursor) % self.capacity
        for store, value in (
            (self.obs, obs),
            (self.act, act),
            (self.prior, prior),
            (self.reward, reward),
            (self.next_obs, next_obs),
            (self.done, done),
            (self.log_pi, log_pi),
        ):
            if value is not None:
                store[idx] = value.to(self.device, torch.float32)
        self.cursor = (self.cursor + n) % self.capacity
        self.filled = min(self.filled + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """Uniform sample (with replacement) of ``batch_size`` filled rows."""
        if self.filled == 0:
            raise ValueError("sampling from an empty replay buffer")
        idx = torch.randint(self.filled, (batch_size,), generator=generator, device=generator.device).to(self.device)
        return Batch(
            self.obs[idx],
            self.act[idx],
            self.prior[idx],
            self.reward[idx],
            self.next_obs[idx],
            self.done[idx],
            self.log_pi[idx],
        )
