"""One step of :func:`lamarl.sim.physics.integrate` for the pair matrix, as one compiled CPU loop (numba).

In torch a step is about 25 small operations over ``[E, N, N, 2]`` and ``[E, N, 2]`` tensors: at one env of
30 robots it costs ~90 µs of dispatch for ~2 µs of arithmetic, and at 1024 envs it writes and reads the
pair tensor several times. The loop visits each pair once and keeps nothing. It makes the same float32
operations in the same order as the torch code, except two, which change only the last bits of a robot in
contact: a pair's distance is ``sqrt(dx^2 + dy^2)`` correctly rounded (torch's ``vector_norm`` differs
from it in the last bit for ~9 % of pairs), and the contact forces on a robot are summed over its partners
in index order (torch's reduction order is its own). ``tests/test_physics.py`` compares the two within
float32 rounding. A NaN position poisons only its own robot here, where torch's 0 x NaN spreads it to its
env; the task refuses non-finite actions before either runs.
"""

from __future__ import annotations

import numpy as np
import torch

from lamarl.jit import jit as _jit

_f32 = np.float32


@_jit
def _step(pos, vel, action, contact, k_contact, radius, half, k_wall, c_wall, mass, dt, v_max, new_pos, new_vel):
    E, N, _ = pos.shape
    zero = _f32(0.0)
    for e in range(E):
        for i in range(N):
            px, py = pos[e, i, 0], pos[e, i, 1]
            cx, cy = zero, zero
            for j in range(N):
                dx = px - pos[e, j, 0]
                dy = py - pos[e, j, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d < contact and d > zero:  # touching, with a direction
                    s = k_contact * (contact - d) / d
                    cx += s * dx
                    cy += s * dy
            for axis in range(2):
                p, v = pos[e, i, axis], vel[e, i, axis]
                low = max(radius - (p + half), zero)  # penetration into the left / bottom wall
                high = max(radius - (half - p), zero)
                touching = (_f32(1.0) if low > zero else zero) + (_f32(1.0) if high > zero else zero)
                wall = k_wall * (low - high) - c_wall * touching * v
                force = (action[e, i, axis] + (cx if axis == 0 else cy)) + wall
                v = min(max(v + force / mass * dt, -v_max), v_max)
                new_vel[e, i, axis] = v
                new_pos[e, i, axis] = p + v * dt


def integrate_kernel(
    pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor, cfg
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`lamarl.sim.physics.integrate` with the pair matrix, for float32 CPU tensors: new (pos, vel)."""
    for t in (pos, vel, action):
        if t.dtype != torch.float32 or t.device.type != "cpu":
            raise TypeError("integrate_kernel needs float32 CPU tensors")
    as_np = lambda t: t.detach().contiguous().numpy()
    new_pos, new_vel = torch.empty_like(pos), torch.empty_like(vel)
    _step(
        as_np(pos), as_np(vel), as_np(action),
        _f32(2.0 * cfg.body_radius), _f32(cfg.k_contact), _f32(cfg.body_radius), _f32(cfg.arena_half),
        _f32(cfg.k_wall), _f32(cfg.c_wall), _f32(cfg.mass), _f32(cfg.dt), _f32(cfg.v_max),
        new_pos.numpy(), new_vel.numpy(),
    )  # fmt: skip
    return new_pos, new_vel
