"""Mean-shift shape assembly (Sun et al., Nat. Commun. 2023), batched, adapted to this simulator.

Follows ``docs/meanshift.md`` (the authors' Matlab code) for the three velocity commands:

* entering ``v_ent = k_enter * g * unit(q - p)``, with ``q`` the nearest cell and ``g`` the grey level of
  the robot's position: 0 inside the shape, rising linearly through a halo of ``halo_width`` metres and
  1 beyond (the Matlab halo is 30 cell rings; §2.1, §3.1);
* exploration ``v_exp = k_fill (m_fill - p) + k_explore (m_exp - p)``: cosine-kernel mean points over all
  cells (fill) and over the cells not occupied by a *neighbour* (explore; the robot itself is not counted),
  within the kernel radius ``r_sense`` (§3.2);
* interaction ``v_int = k_avoid * sum_j (d_c/d - 1) unit(p_i - p_j)`` for neighbours closer than the
  collision distance ``d_c = 2 r_avoid``, plus ``k_consensus * mean_j (v_j - v_i)`` (§3.3).

Adaptation (stated, not hidden):

* The shape pose is known (the simulator gives it, as in the authors' LAMARL environment), so the
  negotiation of §2.4 is not needed; the shape velocity feed-forward is zero.
* The Matlab command is a desired velocity tracked through a first-order lag ``dv/dt = 10 (u - v)``
  (ratio 0.1 at dt 0.01 s). Here the robot is a double integrator driven by a force in [-1, 1]^2, so the
  controller outputs ``clip(k_track (u - v), -1, 1)`` with ``k_track = 10`` (the same lag), after saturating
  ``||u||`` at the simulator's ``v_max`` instead of Matlab's 5 m/s.
* Like the original, Mean-shift sets its ``r_avoid`` from the shape by its equality condition
  (``equality_r_avoid``); ``r_avoid`` in the config overrides it.
* The gains are the Matlab ones (10, 5, 15, 1) except one. They are in 1/s on distances, and the
  LAMARL scale shrinks distances (r_sense 2.5 -> 0.4 m) and speeds (5 -> 0.8 m/s) by about the same
  factor, so they transfer. The exception, stated as a hand tuning: the avoidance gain kappa_a = 25
  was set for dt = 0.01 s; at dt = 0.1 s its discrete loop overshoots, robots chatter into each
  other (R, 300 steps: 11 colliding pairs in the last 100 steps, coverage 0.51). We tried
  25, 10 and 5 on R, L, plus, B, O, T and kept 5, the only one with (almost) no collisions once
  assembled (0-5 pairs in the last 100 steps, coverage 0.56-0.57). Occupancy means "a neighbour within r_avoid of the cell centre" (the paper's
  occupancy radius) instead of Matlab's square of cells.
"""

from __future__ import annotations

import math

import torch
from pydantic import BaseModel, ConfigDict, Field

from lamarl.tasks.assembly import AssemblyTask


def cosine_kernel(distance: torch.Tensor, radius: float) -> torch.Tensor:
    """``0.5 (1 + cos(pi d / r))`` for ``d <= r``, else 0 (Sun et al.'s weight)."""
    w = 0.5 * (1.0 + torch.cos(math.pi * distance / radius))
    return torch.where(distance <= radius, w, torch.zeros_like(w))


class MeanShiftConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    k_enter: float = Field(10.0, description="entering gain kappa")
    halo_width: float = Field(0.6, gt=0, description="grey halo width (m) over which entering speed fades")
    k_fill: float = Field(5.0, description="fill mean-shift gain kappa_1 (1/s)")
    k_explore: float = Field(15.0, description="explore mean-shift gain kappa_2 (1/s)")
    k_avoid: float = Field(5.0, description="collision-avoidance gain kappa_a (Matlab: 25; see module docstring)")
    k_consensus: float = Field(1.0, description="velocity-consensus gain kappa_c")
    k_track: float = Field(10.0, gt=0, description="velocity-tracking gain (1/s), Matlab's lag")
    r_avoid: float | None = Field(
        None, gt=0, description="controller's r_avoid (m); None: Mean-shift's equality for each shape"
    )


def equality_r_avoid(task: AssemblyTask, override: float | None = None) -> torch.Tensor:
    """``[E, 1, 1]`` r_avoid making each env's shape area equal n_robot disks (Mean-shift's condition).

    Mean-shift needs ``n_cell l_cell^2 = n_robot pi r_avoid^2`` and computes its own ``r_avoid`` per shape
    (the paper's point 1 in "Results comparison"); collisions are still judged at the task's ``r_avoid``.
    """
    if override is not None:
        return torch.full((task.n_envs, 1, 1), override, device=task.device)
    area = task.cell_valid.sum(-1) * task.l_cell**2
    return torch.sqrt(area / (task.config.n_robots * math.pi)).view(-1, 1, 1)


class MeanShiftController:
    def __init__(self, config: MeanShiftConfig | None = None) -> None:
        self.config = config or MeanShiftConfig()

    def desired_velocity(self, task: AssemblyTask) -> torch.Tensor:
        """Mean-shift's velocity command ``u`` [E, N, 2] (m/s), before saturation."""
        g, cfg, p = self.config, task.config, task.perception
        pos, vel = task.pos, task.vel
        # entering
        to_q = p.target_cell - pos
        dist_q = to_q.norm(dim=-1, keepdim=True)
        grey = (dist_q / g.halo_width).clamp(max=1.0) * (~p.in_region).unsqueeze(-1)
        v_ent = g.k_enter * grey * to_q / dist_q.clamp_min(1e-8)
        # exploration over the cells within the kernel radius
        rel_c = task.cells.unsqueeze(1) - pos.unsqueeze(2)  # [E, N, C, 2]
        d_c = rel_c.norm(dim=-1)
        rho = cosine_kernel(d_c, cfg.r_sense) * task.cell_valid.unsqueeze(1)
        r_avoid = equality_r_avoid(task, g.r_avoid)
        near_cells = (d_c < r_avoid).to(pos.dtype)  # robot i covers the cell
        covered = near_cells.sum(1, keepdim=True) - near_cells  # covered by robots other than i
        rho_free = rho * (covered <= 0)
        m_fill = (rho.unsqueeze(-1) * rel_c).sum(2) / rho.sum(-1, keepdim=True).clamp_min(1e-12)
        m_exp = (rho_free.unsqueeze(-1) * rel_c).sum(2) / rho_free.sum(-1, keepdim=True).clamp_min(1e-12)
        v_exp = g.k_fill * m_fill + g.k_explore * m_exp
        # interaction
        d = p.pair_dist
        away = pos.unsqueeze(2) - pos.unsqueeze(1)  # p_i - p_j
        d_coll = 2.0 * r_avoid
        mag = torch.where(d < d_coll, d_coll / d.clamp_min(1e-6) - 1.0, torch.zeros_like(d))
        avoid = (mag.unsqueeze(-1) * away / d.clamp_min(1e-6).unsqueeze(-1)).sum(2)
        near = (d <= cfg.r_sense).to(pos.dtype)
        dv = vel.unsqueeze(1) - vel.unsqueeze(2)  # v_j - v_i
        consensus = (near.unsqueeze(-1) * dv).sum(2) / near.sum(-1, keepdim=True).clamp_min(1.0)
        return v_ent + v_exp + g.k_avoid * avoid + g.k_consensus * consensus

    def __call__(self, task: AssemblyTask) -> torch.Tensor:
        u = self.desired_velocity(task)
        v_max = task.config.physics.v_max
        speed = u.norm(dim=-1, keepdim=True)
        u = u * (v_max / speed.clamp_min(1e-12)).clamp(max=1.0)
        return (self.config.k_track * (u - task.vel)).clamp(-1.0, 1.0)
