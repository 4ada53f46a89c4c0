"""Evaluation helpers (lamarl.evaluate): the rim of a shape, where collisions happen."""

from __future__ import annotations

import torch

from lamarl.evaluate import boundary_cells, collision_places
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask


def test_the_rim_is_the_cells_with_fewer_than_four_grid_neighbours_at_any_pose():
    task = AssemblyTask(AssemblyConfig(shapes=("plus", "O", "R")), n_envs=4)
    task.reset(seed=2)  # random rotations and offsets
    rim = boundary_cells(task.cells, task.cell_valid, task.l_cell)
    d = torch.cdist(task.cells.double(), task.cells.double())
    valid = task.cell_valid
    neighbours = ((d < 1.01 * task.l_cell.double().view(-1, 1, 1)) & valid[:, None] & valid[:, :, None]).sum(-1) - 1
    assert torch.equal(rim, valid & (neighbours < 4))
    assert 0 < int(rim.sum()) < int(valid.sum())  # a rim, and an interior


def test_collision_places_split_every_colliding_pair_once():
    task = AssemblyTask(AssemblyConfig(shapes=("T",), n_robots=30), n_envs=2)
    task.reset(seed=0)
    cells = task.cells[:, :30].clone()  # robots packed on the first cells: collisions inside and on the rim
    task.pos = cells + 0.01
    task.perception = task.perceive()
    rim = boundary_cells(task.cells, task.cell_valid, task.l_cell)
    places = collision_places(task.state, rim)
    assert torch.equal(places.sum(-1), task.perception.n_collision_pairs)
    assert int(places[:, 1:].sum()) > 0
