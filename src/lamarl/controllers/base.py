"""The controller contract: the task's state in, one active force per robot out."""

from __future__ import annotations

from typing import Protocol

import torch

from lamarl.tasks.base import Task


class Controller(Protocol):
    """``controller(task) -> [E, N, 2]`` forces (N) for the task's current state.

    A controller reads the task only through the contract: ``task.state`` (a read-only view), plus
    ``task.observation()`` for a learned policy, ``task.generator`` for one that acts at random (so a
    seed fixes the run), and the task's ``n_envs``, ``device`` and spaces. It never writes the state;
    ``tests/test_task_contract.py`` checks both.
    """

    def __call__(self, task: Task) -> torch.Tensor: ...
