"""Shared helpers for the lamarl test suite.

The suite runs on CPU with one torch thread so timings are stable on small CI machines.
``make_task`` builds an :class:`AssemblyTask` and then overwrites its state with a hand-built
configuration (robot positions / velocities and target cells), so tests can check exact values.
"""

from __future__ import annotations

import pytest
import torch

from lamarl.sim.physics import PhysicsConfig
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

torch.set_num_threads(1)


def t32(x) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float32)


def make_task(
    pos,
    vel=None,
    cells=None,
    l_cell: float = 0.1,
    **cfg_kwargs,
) -> AssemblyTask:
    """A one-env task in a hand-built state.

    pos, vel: ``[N, 2]`` (or ``[E, N, 2]``); cells: ``[C, 2]`` (or ``[E, C, 2]``) world positions of the
    target cells, all valid. The config's ``shapes`` only provides a (never used) region bank.
    """
    pos = t32(pos)
    if pos.ndim == 2:
        pos = pos.unsqueeze(0)
    E, N, _ = pos.shape
    vel = torch.zeros_like(pos) if vel is None else t32(vel).reshape(E, N, 2)
    cfg_kwargs.setdefault("shapes", ("plus",))
    # the default swarm's sizes, whatever N: hand-built scenes place robots in its 4.8 m arena
    cfg_kwargs.setdefault("area", 1.6)
    cfg_kwargs.setdefault("physics", PhysicsConfig(arena_half=2.4, body_radius=0.035))
    cfg = AssemblyConfig(n_robots=N, **cfg_kwargs)
    task = AssemblyTask(cfg, n_envs=E)
    task.reset(seed=0)
    task.pos = pos.clone()
    task.vel = vel.clone()
    if cells is not None:
        cells = t32(cells)
        if cells.ndim == 2:
            cells = cells.unsqueeze(0).expand(E, -1, -1)
        task.set_cells(cells, l_cell)
    task.perception = task.perceive()
    return task


def pairs(flat: torch.Tensor) -> list[tuple[float, float]]:
    """A flat ``[2k]`` vector as a list of (x, y) tuples."""
    return [(float(a), float(b)) for a, b in flat.reshape(-1, 2).tolist()]


@pytest.fixture
def tmp_png(tmp_path):
    """Factory: write a PIL image to a .png file in tmp_path and return its path."""

    def write(img, name: str = "shape.png"):
        path = tmp_path / name
        img.save(path)
        return path

    return write


#: a training run of a few seconds (every TrainConfig field that sets the budget)
TINY = dict(
    episodes=4,
    envs=2,
    episode_length=10,
    batch_size=32,
    updates_per_episode=2,
    eval_every=4,
    eval_steps=10,
    eval_shapes=("R",),
    buffer_rows=4000,
    checkpoint_every=2,
)
