"""Mean-shift shape assembly (Sun et al., Nat. Commun. 2023), batched, adapted to this simulator.

Follows ``docs/meanshift.md`` (the authors' Matlab code) for the three velocity commands:

* entering ``v_ent = k_enter * g * unit(q - p)``, with ``q`` the nearest cell and ``g`` the grey level of
  the robot's position: 0 inside the shape, rising linearly through a halo of ``halo_width`` metres and
  1 beyond (the Matlab halo is 30 cell rings; §2.1, §3.1);
* exploration ``v_exp = k_fill (m_fill - p) + k_explore (m_exp - p)``: cosine-kernel mean points over all
  cells (fill) and over the cells not occupied by a *neighbour* (explore; the robot itself is not counted),
  within the kernel radius ``r_sense`` (§3.2). The sums run over the perception's cell window
  (``cell_window_ids``), which holds the kernel's whole support: the sums over all cells, in another order;
* interaction ``v_int = k_avoid * sum_j (d_c/d - 1) unit(p_i - p_j)`` for neighbours closer than the
  collision distance ``d_c = 2 r_avoid``, plus ``k_consensus * mean_j (v_j - v_i)`` (§3.3); both terms
  are shared with the rule controller (:mod:`lamarl.controllers.terms`).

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

import torch
from pydantic import BaseModel, ConfigDict, Field

from lamarl.controllers.terms import (
    cosine_kernel,
    equality_r_avoid,
    pairs_within,
    spring_repulsion,
    velocity_consensus,
)
from lamarl.jit import kernel
from lamarl.sim.neighbours import pair_values
from lamarl.tasks.base import StateView, Task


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


def _cells_around(state: StateView, r_cover: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell ids and distances ``[E, N, W]`` holding every cell within ``r_sense`` (the kernel's support) and
    within ``r_cover`` (what a robot covers) of each robot: the perception's window, unless a robot covers
    cells beyond it; then every cell."""
    p = state.perception
    E, C = state.cells.shape[:2]
    if r_cover < state.r_sense or p.cell_window_ids.shape[-1] == C:
        return p.cell_window_ids, p.cell_window_dist
    ids = torch.where(state.cell_valid, torch.arange(C, device=state.cells.device), -1).unsqueeze(1)
    d = torch.cdist(state.position, state.cells).masked_fill(ids < 0, float("inf"))
    return ids.expand_as(d), d


def _compiled():
    """The compiled exploration sums, or None where numba does not import (torch's sums serve)."""
    return kernel("lamarl.controllers.meanshift_kernel", "exploration_means")


class MeanShiftController:
    def __init__(self, config: MeanShiftConfig | None = None) -> None:
        self.config = config or MeanShiftConfig()

    def desired_velocity(self, state: StateView) -> torch.Tensor:
        """Mean-shift's velocity command ``u`` [E, N, 2] (m/s), before saturation."""
        g, p = self.config, state.perception
        pos = state.position
        # entering
        to_q = p.target_cell - pos
        dist_q = to_q.norm(dim=-1, keepdim=True)
        grey = (dist_q / g.halo_width).clamp(max=1.0) * (~p.in_region).unsqueeze(-1)
        v_ent = g.k_enter * grey * to_q / dist_q.clamp_min(1e-8)
        # exploration over the cells within the kernel radius: the cells each robot was tested against
        r_avoid = equality_r_avoid(state, g.r_avoid)
        ids, d_c = _cells_around(state, float(r_avoid.max()))  # [E, N, W]
        E, C = state.cells.shape[:2]
        compiled = _compiled() if pos.device.type == "cpu" and ids.shape[-1] < C else None
        if compiled is not None:  # a grid window (large swarms): one compiled pass, not ~20 tensor passes
            m_fill, m_exp = compiled(ids, d_c, state.cells, pos, r_avoid, state.r_sense)
            avoid, consensus = self._interaction(state, r_avoid)
            return v_ent + (g.k_fill * m_fill + g.k_explore * m_exp) + avoid + consensus
        safe = ids.clamp_min(0)
        rel_c = state.cells.reshape(-1, 2)[safe + (torch.arange(E, device=pos.device) * C).view(E, 1, 1)]
        rel_c = rel_c - pos.unsqueeze(2)  # [E, N, W, 2]
        rho = cosine_kernel(d_c, state.r_sense) * (ids >= 0)
        near_cells = ((d_c < r_avoid) & (ids >= 0)).to(pos.dtype)  # robot i covers the cell
        count = torch.zeros(E, C, dtype=pos.dtype, device=pos.device).scatter_add_(
            1, safe.view(E, -1), near_cells.view(E, -1)
        )  # robots covering each cell
        covered = torch.gather(count, 1, safe.view(E, -1)).view_as(near_cells) - near_cells  # by robots other than i
        rho_free = rho * (covered <= 0)
        m_fill = (rho.unsqueeze(-1) * rel_c).sum(2) / rho.sum(-1, keepdim=True).clamp_min(1e-12)
        m_exp = (rho_free.unsqueeze(-1) * rel_c).sum(2) / rho_free.sum(-1, keepdim=True).clamp_min(1e-12)
        v_exp = g.k_fill * m_fill + g.k_explore * m_exp
        avoid, consensus = self._interaction(state, r_avoid)
        return v_ent + v_exp + avoid + consensus

    def _interaction(self, state: StateView, r_avoid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Avoidance of the robots closer than 2 r_avoid, and velocity consensus with those within r_sense."""
        g, pos, vel = self.config, state.position, state.velocity
        ids, d = pairs_within(state, max(state.r_sense, 2.0 * float(r_avoid.max())))
        avoid = spring_repulsion(pos, pair_values(pos, ids), d, 2.0 * r_avoid, g.k_avoid, unit=True, eps=1e-6)
        consensus = velocity_consensus(vel, pair_values(vel, ids), d <= state.r_sense, g.k_consensus)
        return avoid, consensus

    def __call__(self, task: Task) -> torch.Tensor:
        state = task.state
        u = self.desired_velocity(state)
        speed = u.norm(dim=-1, keepdim=True)
        u = u * (state.v_max / speed.clamp_min(1e-12)).clamp(max=1.0)
        return (self.config.k_track * (u - state.velocity)).clamp(-1.0, 1.0)
