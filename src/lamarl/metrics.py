"""Evaluation metrics of the paper (batched, on the simulator's device).

* ``coverage_rate`` (M1) = n_occupied / n_cell, a cell occupied when a robot is within ``r_avoid``.
* ``voronoi_uniformity`` (M2) = sum_i (n_v,i - mean n_v)^2 / n_robot, with n_v,i the number of cells
  whose nearest robot is i (the cells of robot i's Voronoi region). Lower is more uniform.
* ``voronoi_uniformity_official``: the formula of the authors' evaluation wrapper,
  ``(var(c) - min(c)) / (max(c) - min(c))`` over the counts ``c`` (docs/authors_code.md, "Evaluation").
  It is not a normalised variance: it subtracts a count from a variance, so it goes negative for good
  configurations. Offered to compare with the authors' numbers; ``M2`` stays the headline.
"""

from __future__ import annotations

import torch

from lamarl.sim.neighbours import pair_distances


def _check(pos: torch.Tensor, cells: torch.Tensor, cell_valid: torch.Tensor) -> None:
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"pos has shape {tuple(pos.shape)}, expected [n_envs, n_robots, 2]")
    if cells.ndim != 3 or cells.shape[0] != pos.shape[0] or cells.shape[-1] != 2:
        raise ValueError(f"cells has shape {tuple(cells.shape)}, expected [{pos.shape[0]}, n_cell, 2]")
    if cell_valid.shape != cells.shape[:2]:
        raise ValueError(f"cell_valid has shape {tuple(cell_valid.shape)}, expected {tuple(cells.shape[:2])}")


def coverage_rate(pos: torch.Tensor, cells: torch.Tensor, cell_valid: torch.Tensor, r_avoid: float) -> torch.Tensor:
    """M1 per env ``[E]``: fraction of (valid) cells with a robot closer than ``r_avoid``.

    pos [E, N, 2], cells [E, C, 2] (padded), cell_valid [E, C] bool.
    """
    _check(pos, cells, cell_valid)
    occupied = (torch.cdist(cells, pos) < r_avoid).any(-1) & cell_valid
    return occupied.sum(-1) / cell_valid.sum(-1).clamp_min(1)


def voronoi_counts(pos: torch.Tensor, cells: torch.Tensor, cell_valid: torch.Tensor) -> torch.Tensor:
    """``[E, N]`` number of cells whose nearest robot is robot i (ties: lowest robot index)."""
    _check(pos, cells, cell_valid)
    owner = torch.cdist(cells, pos).argmin(-1)  # [E, C]
    counts = torch.zeros(pos.shape[:2], dtype=torch.float32, device=pos.device)
    return counts.scatter_add_(1, owner, cell_valid.to(torch.float32))


def voronoi_uniformity(pos: torch.Tensor, cells: torch.Tensor, cell_valid: torch.Tensor) -> torch.Tensor:
    """M2 per env ``[E]``: population variance of the Voronoi cell counts (the paper's definition)."""
    return uniformity_of_counts(voronoi_counts(pos, cells, cell_valid))


def voronoi_uniformity_official(pos: torch.Tensor, cells: torch.Tensor, cell_valid: torch.Tensor) -> torch.Tensor:
    """The authors' formula per env ``[E]``: ``(var(c) - min(c)) / (max(c) - min(c))``; 0 when all counts are equal."""
    return official_uniformity_of_counts(voronoi_counts(pos, cells, cell_valid))


def uniformity_of_counts(counts: torch.Tensor) -> torch.Tensor:
    """M2 from Voronoi counts ``[E, N]`` (so a caller needing both variants counts once)."""
    return counts.var(-1, unbiased=False)


def official_uniformity_of_counts(counts: torch.Tensor) -> torch.Tensor:
    """The authors' M2 formula from Voronoi counts ``[E, N]``."""
    lo, hi = counts.min(-1).values, counts.max(-1).values
    var = counts.var(-1, unbiased=False)
    span = hi - lo
    return torch.where(span > 0, (var - lo) / span.clamp_min(1e-12), torch.zeros_like(var))


def collision_pairs(pos: torch.Tensor, r_avoid: float) -> torch.Tensor:
    """``[E]`` number of robot pairs closer than ``2 r_avoid``, from the task's distances."""
    d = pair_distances(pos)
    close = torch.triu(d < 2.0 * r_avoid, diagonal=1)
    return close.sum((1, 2))
