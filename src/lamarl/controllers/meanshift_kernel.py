"""Mean-shift's exploration sums (:mod:`lamarl.controllers.meanshift`) as one compiled CPU loop (numba).

At 1000 robots the sums over each robot's window of ~185 cells are some twenty tensor passes and half of a
closed-loop step. This loop makes one pass per robot after one per env for the cell counts. Its numbers are
not torch's to the last bit (another summation order, in float64), so the controller uses it only
where the perception is a grid window (large swarms), and the default 30-robot swarm keeps torch's sums.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from lamarl.jit import jit

_f32 = np.float32


@jit
def _exploration(ids, d, cells, pos, r_avoid, r_sense, count, m_fill, m_exp):
    E, N, W = ids.shape
    pi32, rs32 = _f32(math.pi), _f32(r_sense)
    for e in range(E):
        count[:] = 0
        for n in range(N):
            for w in range(W):
                c = ids[e, n, w]
                if c >= 0 and d[e, n, w] < r_avoid[e]:
                    count[c] += 1
        for n in range(N):
            sx = sy = s = fx = fy = f = 0.0
            px, py = pos[e, n, 0], pos[e, n, 1]
            for w in range(W):
                c = ids[e, n, w]
                dist = d[e, n, w]
                if c < 0 or not dist <= r_sense:
                    continue
                # float32 like torch's kernel (cosine_kernel), and twice as fast as a float64 cosine
                rho = _f32(0.5) * (_f32(1.0) + math.cos(pi32 * dist / rs32))
                rx, ry = cells[e, c, 0] - px, cells[e, c, 1] - py
                sx += rho * rx
                sy += rho * ry
                s += rho
                mine = 1 if dist < r_avoid[e] else 0
                if count[c] - mine <= 0:  # no other robot covers the cell
                    fx += rho * rx
                    fy += rho * ry
                    f += rho
            s, f = max(s, 1e-12), max(f, 1e-12)
            m_fill[e, n, 0], m_fill[e, n, 1] = sx / s, sy / s
            m_exp[e, n, 0], m_exp[e, n, 1] = fx / f, fy / f


def exploration_means(
    ids: torch.Tensor, d: torch.Tensor, cells: torch.Tensor, pos: torch.Tensor, r_avoid: torch.Tensor, r_sense: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(m_fill, m_exp)`` [E, N, 2]: the cosine-kernel mean offsets to all cells of each robot's window and to
    those no other robot covers (within ``r_avoid`` [E, 1, 1] of it); CPU float32 tensors."""
    E, N, _ = pos.shape
    as_np = lambda t: t.detach().contiguous().numpy()
    m_fill = torch.empty(E, N, 2, dtype=torch.float32)
    m_exp = torch.empty(E, N, 2, dtype=torch.float32)
    count = np.zeros(cells.shape[1], np.int64)
    _exploration(
        as_np(ids), as_np(d), as_np(cells), as_np(pos), as_np(r_avoid.reshape(E).float()), float(r_sense), count,
        m_fill.numpy(), m_exp.numpy(),
    )  # fmt: skip
    return m_fill, m_exp
