"""Evaluation metrics (lamarl.metrics) on hand-built configurations with known answers."""

from __future__ import annotations

import pytest
import torch

from lamarl.metrics import (
    collision_pairs,
    coverage_rate,
    voronoi_counts,
    voronoi_uniformity,
    voronoi_uniformity_official,
)

SQUARE = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]  # 4 cells on a unit square


def t(x):
    return torch.as_tensor(x, dtype=torch.float32)


def cells_of(*envs):
    cells = t(envs)
    return cells, torch.ones(cells.shape[:2], dtype=torch.bool)


def test_coverage_four_cells_two_robots():
    cells, valid = cells_of(SQUARE)
    pos = t([[[0.05, 0.0], [1.0, 1.05]]])  # covers cells 0 and 3 at r_avoid 0.1
    torch.testing.assert_close(coverage_rate(pos, cells, valid, 0.1), t([0.5]))
    # distances: (1,0) is 0.95 from robot 0 ; (0,1) is 1.00125 from both robots
    torch.testing.assert_close(coverage_rate(pos, cells, valid, 0.9), t([0.5]))
    torch.testing.assert_close(coverage_rate(pos, cells, valid, 0.96), t([0.75]))
    torch.testing.assert_close(coverage_rate(pos, cells, valid, 1.01), t([1.0]))


def test_coverage_is_strict_and_one_robot_can_cover_several_cells():
    cells, valid = cells_of([[0.0, 0.0], [0.5, 0.0], [0.25, 0.0]])
    pos = t([[[0.25, 0.0]]])
    # distance 0.25 to the outer cells is not < 0.25
    torch.testing.assert_close(coverage_rate(pos, cells, valid, 0.25), t([1 / 3]))
    torch.testing.assert_close(coverage_rate(pos, cells, valid, 0.26), t([1.0]))


def test_coverage_ignores_padded_cells_and_is_per_env():
    cells = t([SQUARE + [[5.0, 5.0]], SQUARE + [[9.0, 9.0]]])
    valid = torch.ones(2, 5, dtype=torch.bool)
    valid[:, 4] = False  # padding (another shape of the batch has 5 cells)
    pos = t([[[0.0, 0.0], [5.0, 5.0]], [[0.0, 0.0], [1.0, 0.0]]])
    # env 0: the robot on the padded cell covers nothing real -> 1/4 ; env 1: 2/4
    torch.testing.assert_close(coverage_rate(pos, cells, valid, 0.1), t([0.25, 0.5]))


def test_voronoi_equal_split_is_perfectly_uniform():
    cells, valid = cells_of(SQUARE)
    pos = t([[[0.1, 0.5], [1.2, 0.5]]])  # robot 0 owns the x=0 cells, robot 1 the x=1 cells
    torch.testing.assert_close(voronoi_counts(pos, cells, valid), t([[2.0, 2.0]]))
    torch.testing.assert_close(voronoi_uniformity(pos, cells, valid), t([0.0]))
    torch.testing.assert_close(voronoi_uniformity_official(pos, cells, valid), t([0.0]))  # span 0 -> 0


def test_voronoi_one_robot_owns_everything():
    cells, valid = cells_of(SQUARE)
    pos = t([[[0.1, 0.5], [3.0, 0.5]]])
    torch.testing.assert_close(voronoi_counts(pos, cells, valid), t([[4.0, 0.0]]))
    # counts [4, 0]: mean 2, population variance 4 ; authors: (4 - 0) / (4 - 0) = 1
    torch.testing.assert_close(voronoi_uniformity(pos, cells, valid), t([4.0]))
    torch.testing.assert_close(voronoi_uniformity_official(pos, cells, valid), t([1.0]))


def test_voronoi_three_robots_hand_computed():
    cells, valid = cells_of(SQUARE)
    pos = t([[[0.0, 0.1], [1.0, 1.1], [5.0, 5.0]]])
    # robot 0 owns (0,0),(1,0),(0,1) ; robot 1 owns (1,1) ; robot 2 nothing -> [3, 1, 0]
    torch.testing.assert_close(voronoi_counts(pos, cells, valid), t([[3.0, 1.0, 0.0]]))
    # var = ((5/3)^2 + (1/3)^2 + (4/3)^2) / 3 = 14/9 ; authors: (14/9 - 0) / (3 - 0) = 14/27
    torch.testing.assert_close(voronoi_uniformity(pos, cells, valid), t([14 / 9]))
    torch.testing.assert_close(voronoi_uniformity_official(pos, cells, valid), t([14 / 27]))


def test_voronoi_official_goes_negative_for_good_configurations():
    # counts [3, 2, 2]: var = 2/9, min 2, max 3 -> (2/9 - 2) / 1 = -16/9 (the authors' formula, kept as is)
    cells, valid = cells_of([[0, 0], [0, 0.2], [0, 0.4], [5, 0], [5, 0.2], [10, 0], [10, 0.2]])
    pos = t([[[0, 0.2], [5, 0.1], [10, 0.1]]])
    torch.testing.assert_close(voronoi_counts(pos, cells, valid), t([[3.0, 2.0, 2.0]]))
    torch.testing.assert_close(voronoi_uniformity_official(pos, cells, valid), t([2 / 9 - 2.0]))


def test_voronoi_counts_skip_padded_cells():
    cells = t([SQUARE + [[0.0, 0.05]]])
    valid = torch.tensor([[True, True, True, True, False]])
    pos = t([[[0.1, 0.5], [1.2, 0.5]]])
    counts = voronoi_counts(pos, cells, valid)
    torch.testing.assert_close(counts, t([[2.0, 2.0]]))
    assert float(counts.sum()) == 4.0


def test_voronoi_variants_are_zero_for_equal_counts_of_any_size():
    # 3 robots, 6 cells, 2 each: both variants 0
    cells, valid = cells_of([[0, 0], [0, 0.2], [5, 0], [5, 0.2], [10, 0], [10, 0.2]])
    pos = t([[[0, 0.1], [5, 0.1], [10, 0.1]]])
    torch.testing.assert_close(voronoi_counts(pos, cells, valid), t([[2.0, 2.0, 2.0]]))
    assert float(voronoi_uniformity(pos, cells, valid)) == 0.0
    assert float(voronoi_uniformity_official(pos, cells, valid)) == 0.0


def test_collision_pairs():
    pos = t([[[0.0, 0.0], [0.15, 0.0], [0.45, 0.0], [0.6, 0.0]], [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])
    # env 0: (0,1) at 0.15 and (2,3) at 0.15 are < 0.2 ; (1,2) at 0.3 is not
    torch.testing.assert_close(collision_pairs(pos, 0.1), torch.tensor([2, 0]))
    torch.testing.assert_close(collision_pairs(pos, 0.2), torch.tensor([3, 0]))  # < 0.4 adds (1,2)


@pytest.mark.parametrize(
    "pos,cells,valid",
    [
        (torch.zeros(4, 2), torch.zeros(1, 3, 2), torch.ones(1, 3, dtype=torch.bool)),
        (torch.zeros(1, 4, 3), torch.zeros(1, 3, 2), torch.ones(1, 3, dtype=torch.bool)),
        (torch.zeros(2, 4, 2), torch.zeros(1, 3, 2), torch.ones(1, 3, dtype=torch.bool)),
        (torch.zeros(1, 4, 2), torch.zeros(1, 3, 2), torch.ones(1, 4, dtype=torch.bool)),
    ],
)
def test_shape_errors(pos, cells, valid):
    with pytest.raises(ValueError):
        coverage_rate(pos, cells, valid, 0.1)
    with pytest.raises(ValueError):
        voronoi_counts(pos, cells, valid)
