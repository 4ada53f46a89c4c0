"""Uniform random forces in [-1, 1]^2, drawn from the task's generator (seeded, reproducible)."""

from __future__ import annotations

import torch

from lamarl.tasks.base import Task


class RandomController:
    """``U(-1, 1)^2`` force per robot and step."""

    def __call__(self, task: Task) -> torch.Tensor:
        state = task.state
        shape = (state.n_envs, state.n_robots, 2)
        return torch.rand(shape, generator=task.generator, device=state.device) * 2.0 - 1.0
