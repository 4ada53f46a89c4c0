"""Double-integrator disk robots with Hooke-law contacts and spring-damper walls.

Matches the authors' environment (docs/authors_code.md#physics): mass 1, dt 0.1, body radius 0.035, robot-robot
spring k 30 on overlap, walls at +-2.4 with spring 100 and damping 5, velocity clipped per component
to +-0.8, semi-implicit Euler (v first, then p with the new v). No drag (the authors define one but
never use it). Every tensor is batch-first: ``[n_envs, n_robots, 2]``.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field

from lamarl.jit import kernel
from lamarl.sim.neighbours import pair_values, use_list, within_radius


class PhysicsConfig(BaseModel):
    """Physical constants (SI units). Defaults are the authors' values."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mass: float = Field(1.0, gt=0, description="robot mass m (kg)")
    dt: float = Field(0.1, gt=0, description="time step (s)")
    body_radius: float = Field(0.035, gt=0, description="physical disk radius (m); contact when closer than 2x")
    k_contact: float = Field(30.0, ge=0, description="robot-robot Hooke constant (N/m)")
    arena_half: float = Field(2.4, gt=0, description="walls at x, y = +-arena_half (m)")
    k_wall: float = Field(100.0, ge=0, description="wall Hooke constant (N/m)")
    c_wall: float = Field(5.0, ge=0, description="wall damping (N s/m), applied while touching")
    v_max: float = Field(0.8, gt=0, description="per-component velocity clip (m/s)")


def contact_forces(pos: torch.Tensor, cfg: PhysicsConfig, pairs: str = "auto") -> torch.Tensor:
    """Pairwise Hooke forces ``k * overlap * unit(p_i - p_j)`` summed over j; ``[E, N, 2]`` -> ``[E, N, 2]``.

    Symmetric by construction (Newton's third law); coincident robots exert no force (no direction).
    ``pairs``: the touching robots from the pair matrix or, for large swarms, a neighbour list
    (:mod:`lamarl.sim.neighbours`; ``"auto"`` chooses by size).
    """
    contact = 2.0 * cfg.body_radius
    if use_list(pos.shape[1], pairs):
        ids, dist = within_radius(pos, contact, cfg.arena_half)
        diff = pos.unsqueeze(2) - pair_values(pos, ids)  # [E, N, K, 2], p_i - p_j
    else:
        diff = pos.unsqueeze(2) - pos.unsqueeze(1)  # [E, N, N, 2], p_i - p_j
        dist = torch.linalg.vector_norm(diff, dim=-1)
    overlap = (contact - dist).clamp_min(0.0)
    scale = torch.where(dist > 0, cfg.k_contact * overlap / dist.clamp_min(1e-12), torch.zeros_like(dist))
    return (scale.unsqueeze(-1) * diff).sum(2)


def wall_forces(pos: torch.Tensor, vel: torch.Tensor, cfg: PhysicsConfig) -> torch.Tensor:
    """Spring pushing inward by the penetration depth, plus ``-c_wall * v`` along the touched axis."""
    r, half = cfg.body_radius, cfg.arena_half
    low_pen = (r - (pos + half)).clamp_min(0.0)  # penetration into the left / bottom wall
    high_pen = (r - (half - pos)).clamp_min(0.0)  # right / top wall
    spring = cfg.k_wall * (low_pen - high_pen)
    touching = (low_pen > 0).to(pos.dtype) + (high_pen > 0).to(pos.dtype)
    return spring - cfg.c_wall * touching * vel


def integrate(
    pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor, cfg: PhysicsConfig, pairs: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """One semi-implicit Euler step under active force ``action`` [E, N, 2] (newtons).

    With the pair matrix on the CPU in float32 the compiled loop of :mod:`lamarl.sim.physics_kernel` makes it
    (10x faster at one env of 30 robots), equal to this code within float32 rounding."""
    if _compiled(pos, vel, action, pairs):
        return kernel("lamarl.sim.physics_kernel", "integrate_kernel")(pos, vel, action, cfg)
    return integrate_torch(pos, vel, action, cfg, pairs)


def integrate_torch(
    pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor, cfg: PhysicsConfig, pairs: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`integrate` in tensor operations (any device, differentiable)."""
    force = action + contact_forces(pos, cfg, pairs) + wall_forces(pos, vel, cfg)
    vel = (vel + force / cfg.mass * cfg.dt).clamp(-cfg.v_max, cfg.v_max)
    return pos + vel * cfg.dt, vel


def _compiled(pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor, pairs: str) -> bool:
    """Whether the compiled step applies: CPU float32 tensors of one shape ``[E, N, 2]`` (the loop neither
    broadcasts nor checks bounds), no gradient wanted, the pair matrix."""
    tensors = (pos, vel, action)
    return (
        pos.dim() == 3
        and pos.shape[-1] == 2
        and vel.shape == pos.shape == action.shape
        and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)
        and not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))
        and not use_list(pos.shape[1], pairs)
        and kernel("lamarl.sim.physics_kernel", "integrate_kernel") is not None
    )
