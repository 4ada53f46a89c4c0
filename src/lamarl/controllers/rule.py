"""The authors' simplified Mean-shift-like "rule" controller (docs/authors_code.md#rule-controller; the AIRL expert).

a_i = clip(v_ent + v_exp + v_int, -1, 1) per component, with gains k1, k2, k3 = 1, 15, 17:

* v_ent = 0 inside the shape, else ``k1 * unit(target - p_i) - v_i``;
* v_exp = ``k2 * sum_k psi_k (c_k - p_i) / sum_k psi_k`` over the cells listed in the observation;
* ``r_avoid`` is the authors' formula (Mean-shift's equality, docs/authors_code.md#shapes-and-r_avoid) unless given;
* v_int = ``k3 (d_c / d - 1)(p_i - p_j)`` for every robot j closer than the collision distance
  ``d_c = 2 r_avoid`` (a linear spring), plus ``5 * mean_j (v_j - v_i)`` over all robots within r_sense
  (both terms shared with Mean-shift, :mod:`lamarl.controllers.terms`).
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict

from lamarl.controllers.terms import (
    cosine_kernel,
    equality_r_avoid,
    pairs_within,
    spring_repulsion,
    velocity_consensus,
)
from lamarl.sim.neighbours import pair_values
from lamarl.tasks.base import Task


class RuleConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    k_enter: float = 1.0
    k_explore: float = 15.0
    k_avoid: float = 17.0
    k_consensus: float = 5.0
    r_avoid: float | None = None  # None: the equality r_avoid of each shape, as the authors' code computes


class RuleController:
    def __init__(self, config: RuleConfig | None = None) -> None:
        self.config = config or RuleConfig()

    def __call__(self, task: Task) -> torch.Tensor:
        g, state = self.config, task.state
        p, pos, vel = state.perception, state.position, state.velocity
        to_target = p.target_cell - pos
        unit = to_target / (to_target.norm(dim=-1, keepdim=True) + 1e-8)
        v_ent = torch.where(p.in_region.unsqueeze(-1), torch.zeros_like(pos), g.k_enter * unit - vel)
        # the cells of the observation, as the authors' rule (under their layout: occupied ones too, outside)
        rel_cells = (p.obs_cell_pos - pos.unsqueeze(2)) * p.obs_cell_mask.unsqueeze(-1)
        psi = cosine_kernel(rel_cells.norm(dim=-1), state.r_sense) * p.obs_cell_mask
        v_exp = g.k_explore * (psi.unsqueeze(-1) * rel_cells).sum(2) / psi.sum(-1, keepdim=True).clamp_min(1e-8)
        d_c = 2.0 * equality_r_avoid(state, g.r_avoid)
        ids, d = pairs_within(state, max(state.r_sense, float(d_c.max())))  # [E, N, P]
        avoid = spring_repulsion(pos, pair_values(pos, ids), d, d_c, g.k_avoid, unit=False, eps=1e-8)
        consensus = velocity_consensus(vel, pair_values(vel, ids), d < state.r_sense, g.k_consensus)
        return (v_ent + v_exp + avoid + consensus).clamp(-1.0, 1.0)
