"""Terms shared by the hand-written controllers (Mean-shift, rule), batch-first ``[E, N, ...]``.

One sign convention: a term is the velocity command it adds to robot i, so repulsion is positive along
``p_i - p_j`` (away from the neighbour) and consensus along ``v_j - v_i``.
"""

from __future__ import annotations

import math

import torch

from lamarl.sim.neighbours import pair_distances
from lamarl.tasks.base import StateView


def cosine_kernel(distance: torch.Tensor, radius: float) -> torch.Tensor:
    """``0.5 (1 + cos(pi d / r))`` for ``d <= r``, else 0 (Sun et al.'s weight)."""
    w = 0.5 * (1.0 + torch.cos(math.pi * distance / radius))
    return torch.where(distance <= radius, w, torch.zeros_like(w))


def equality_r_avoid(state: StateView, override: float | None = None) -> torch.Tensor:
    """``[E, 1, 1]`` r_avoid (m) making each env's shape area equal n_robot disks (Mean-shift's condition).

    Mean-shift needs ``n_cell l_cell^2 = n_robot pi r_avoid^2`` and computes its own ``r_avoid`` per shape
    (the paper's point 1 in "Results comparison"); collisions are still judged at the task's ``r_avoid``.
    """
    if override is not None:
        return torch.full((state.n_envs, 1, 1), override, device=state.device)
    area = state.cell_valid.sum(-1) * state.l_cell**2
    return torch.sqrt(area / (state.n_robots * math.pi)).view(-1, 1, 1)


def pairs_within(state: StateView, radius: float) -> tuple[torch.Tensor | None, torch.Tensor]:
    """The perception's robot pairs ``(ids, dist)`` when they hold every robot within ``radius`` (m);
    else the pair matrix (ids None, inf on the diagonal), for a controller reaching past the task's list."""
    p = state.perception
    if float(p.pair_reach.min()) >= radius:
        return p.pair_ids, p.pair_dist
    return None, pair_distances(state.position)


def spring_repulsion(
    pos: torch.Tensor,
    other: torch.Tensor,
    dist: torch.Tensor,
    d_c: torch.Tensor | float,
    gain: float,
    *,
    unit: bool,
    eps: float,
) -> torch.Tensor:
    """``gain * sum_j (d_c / d_ij - 1) w_ij`` over the robots j closer than ``d_c`` (m): ``[E, N, 2]``.

    ``w_ij = p_i - p_j`` (the authors' rule: a linear spring) or its unit vector (``unit``, Mean-shift).
    ``other`` ``[E, N, P, 2]`` holds the pair partners' positions and ``dist`` ``[E, N, P]`` their distances
    (the perception's pairs, :func:`lamarl.sim.neighbours.pair_values`; inf for no partner). Distances are
    floored at ``eps`` (m) against division by zero (each controller keeps its own floor).
    """
    away = pos.unsqueeze(2) - other  # [E, i, j, 2] = p_i - p_j
    mag = torch.where(dist < d_c, d_c / dist.clamp_min(eps) - 1.0, torch.zeros_like(dist))
    push = mag.unsqueeze(-1) * away
    if unit:
        push = push / dist.clamp_min(eps).unsqueeze(-1)
    return gain * push.sum(2)


def velocity_consensus(vel: torch.Tensor, other: torch.Tensor, near: torch.Tensor, gain: float) -> torch.Tensor:
    """``gain * mean_j (v_j - v_i)`` over the partners j with ``near[e, i, j]`` (0 when none): ``[E, N, 2]`` m/s.

    ``other`` ``[E, N, P, 2]``: the partners' velocities; ``near`` ``[E, N, P]`` bool is the caller's
    neighbourhood (Mean-shift: ``d <= r_sense``, the rule: ``<``).
    """
    w = near.to(vel.dtype)
    dv = other - vel.unsqueeze(2)  # [E, i, j, 2] = v_j - v_i
    return gain * (w.unsqueeze(-1) * dv).sum(2) / w.sum(-1, keepdim=True).clamp_min(1.0)
