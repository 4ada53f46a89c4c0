"""Uniform random forces in [-1, 1]^2, drawn from the task's generator (seeded, reproducible)."""

from __future__ import annotations

import torch

from lamarl.tasks.assembly import AssemblyTask


class RandomController:
    """``U(-1, 1)^2`` force per robot and step."""

    def __call__(self, task: AssemblyTask) -> torch.Tensor:
        shape = (task.n_envs, task.config.n_robots, 2)
        return torch.rand(shape, generator=task.generator, device=task.device) * 2.0 - 1.0
