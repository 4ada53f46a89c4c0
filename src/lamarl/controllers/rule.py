"""The authors' simplified Mean-shift-like "rule" controller (docs/authors_code.md#rule-controller; the AIRL expert).

a_i = clip(v_ent + v_exp + v_int, -1, 1) per component, with gains k1, k2, k3 = 1, 15, 17:

* v_ent = 0 inside the shape, else ``k1 * unit(target - p_i) - v_i``;
* v_exp = ``k2 * sum_k psi_k (c_k - p_i) / sum_k psi_k`` over the cells listed in the observation;
* ``r_avoid`` is the authors' formula (Mean-shift's equality, docs/authors_code.md#shapes-and-r_avoid) unless given;
* v_int = ``-k3 (d_c / d - 1)(p_j - p_i)`` for every robot j closer than the collision distance
  ``d_c = 2 r_avoid`` (a linear spring), plus ``5 * mean_j (v_j - v_i)`` over all robots within r_sense.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict

from lamarl.controllers.meanshift import cosine_kernel, equality_r_avoid
from lamarl.tasks.assembly import AssemblyTask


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

    def __call__(self, task: AssemblyTask) -> torch.Tensor:
        g, cfg, p = self.config, task.config, task.perception
        pos, vel = task.pos, task.vel
        to_target = p.target_cell - pos
        unit = to_target / (to_target.norm(dim=-1, keepdim=True) + 1e-8)
        v_ent = torch.where(p.in_region.unsqueeze(-1), torch.zeros_like(pos), g.k_enter * unit - vel)
        rel_cells = (p.cell_pos - pos.unsqueeze(2)) * p.cell_mask.unsqueeze(-1)
        psi = cosine_kernel(rel_cells.norm(dim=-1), cfg.r_sense) * p.cell_mask
        v_exp = g.k_explore * (psi.unsqueeze(-1) * rel_cells).sum(2) / psi.sum(-1, keepdim=True).clamp_min(1e-8)
        d = p.pair_dist  # [E, N, N], inf on the diagonal
        rel = pos.unsqueeze(1) - pos.unsqueeze(2)  # [E, i, j, 2] = p_j - p_i
        d_c = 2.0 * equality_r_avoid(task, g.r_avoid)
        spring = torch.where(d < d_c, d_c / d.clamp_min(1e-8) - 1.0, torch.zeros_like(d))
        avoid = -g.k_avoid * (spring.unsqueeze(-1) * rel).sum(2)
        near = (d < cfg.r_sense).to(pos.dtype)
        dv = vel.unsqueeze(1) - vel.unsqueeze(2)
        consensus = g.k_consensus * (near.unsqueeze(-1) * dv).sum(2) / near.sum(-1, keepdim=True).clamp_min(1.0)
        return (v_ent + v_exp + avoid + consensus).clamp(-1.0, 1.0)
