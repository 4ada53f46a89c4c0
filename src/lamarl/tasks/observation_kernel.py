"""The observation vectors of :class:`lamarl.tasks.assembly.AssemblyTask` as one compiled CPU loop (numba).

torch builds them from two gathers of the neighbours' states, four masked differences and a concatenation
of six parts: about 25 passes over small tensors, ~60 µs of dispatch at one env of 30 robots. The loop
writes each number once, with the same float32 operations (differences, and products with the 0/1 mask),
so the vectors are torch's bit for bit, signed zeros included (``tests/test_assembly_task.py``).
"""

from __future__ import annotations

import numpy as np
import torch

from lamarl.jit import jit as _jit

_f32 = np.float32


@_jit
def _fill(pos, vel, neighbor_ids, neighbor_mask, in_region, target_cell, cell_pos, cell_mask, official, out):
    E, N, K = neighbor_ids.shape
    M = cell_pos.shape[2]
    zero, one = _f32(0.0), _f32(1.0)
    flat_cells = np.ascontiguousarray(cell_pos).reshape(E, N, 2 * M)  # a view where it is contiguous already
    for e in range(E):
        for i in range(N):
            row = out[e, i]
            px, py, vx, vy = pos[e, i, 0], pos[e, i, 1], vel[e, i, 0], vel[e, i, 1]
            row[0], row[1], row[2], row[3] = px, py, vx, vy
            for k in range(K):
                j = max(neighbor_ids[e, i, k], 0)  # padded slots read robot 0, times a zero mask
                w = one if neighbor_mask[e, i, k] else zero
                row[4 + 4 * k] = (pos[e, j, 0] - px) * w
                row[5 + 4 * k] = (pos[e, j, 1] - py) * w
                row[6 + 4 * k] = (vel[e, j, 0] - vx) * w
                row[7 + 4 * k] = (vel[e, j, 1] - vy) * w
            h = 4 + 4 * K
            inside = in_region[e, i]
            row[h] = zero if inside else target_cell[e, i, 0] - px
            row[h + 1] = zero if inside else target_cell[e, i, 1] - py
            h += 2
            if official:  # the authors' extra part: the velocity to cancel while outside the shape
                row[h] = zero if inside else -vx
                row[h + 1] = zero if inside else -vy
                h += 2
            # the cells' x and y as one flat run, so that the loop is vectorised (1.2-1.6x faster at 1024 envs)
            src, listed, dst = flat_cells[e, i], cell_mask[e, i], row[h : h + 2 * M]
            for t in range(2 * M):
                dst[t] = src[t] - (py if t & 1 else px) if listed[t >> 1] else zero


def observation_kernel(pos, vel, perception, official: bool) -> torch.Tensor:
    """``[E, N, obs_dim]`` for float32 CPU tensors, equal to the task's torch construction."""
    p = perception
    E, N, K = p.neighbor_ids.shape
    M = p.obs_cell_mask.shape[2]
    as_np = lambda t: t.detach().contiguous().numpy()
    out = torch.empty(E, N, 6 + 4 * K + 2 * M + (2 if official else 0), dtype=torch.float32)
    _fill(
        as_np(pos), as_np(vel), as_np(p.neighbor_ids), as_np(p.neighbor_mask), as_np(p.in_region),
        as_np(p.target_cell), as_np(p.obs_cell_pos), as_np(p.obs_cell_mask), official, out.numpy(),
    )  # fmt: skip
    return out
