"""The neighbour list of :func:`lamarl.sim.neighbours.within_radius` as compiled CPU loops (numba).

A counting sort buckets the robots into the same square cells the torch version uses (sides a little wider
than the radius), each robot tests the robots of its 3 x 3 block, and an insertion sort orders its few
partners nearest first (ties by robot id). The torch version needs an argsort, two binary searches and a
top-k over ``[E, N, 9 M]`` candidates (``M`` the fullest cell's count); this is one pass over the
candidates. Same partners, same order where distances differ; a distance is the correctly rounded float32
``sqrt(dx^2 + dy^2)``, where torch's vectorised square root is off by one unit in the last place for
about 1 value in 200 (``tests/test_neighbours.py`` checks both against a brute force).
"""

from __future__ import annotations

import numpy as np
import torch

from lamarl.jit import jit as _jit

_f32 = np.float32


@_jit
def _partner_lists(pos, radius, extent, G):
    """Every robot's partners within ``radius``, nearest first (ties by robot id), as flat arrays with
    per-robot offsets [E*N+1]. Robots are sorted by cell, and each cell of a robot's 3 x 3 block is found
    by binary search, so memory grows with the robots, not with the cells."""
    E, N, _ = pos.shape
    side = 2.0 * extent / G
    r = _f32(radius)
    cell = np.empty(N, np.int64)
    offsets = np.zeros(E * N + 1, np.int64)
    cap = max(64, 16 * E * N)
    out_ids = np.empty(cap, np.int64)
    out_d = np.empty(cap, np.float32)
    used = 0
    for e in range(E):
        for n in range(N):
            fx = np.floor((np.float64(pos[e, n, 0]) + extent) / side)
            fy = np.floor((np.float64(pos[e, n, 1]) + extent) / side)
            cx = 0 if fx != fx else int(min(max(fx, 0.0), G - 1.0))  # NaN: the first cell, found by no one
            cy = 0 if fy != fy else int(min(max(fy, 0.0), G - 1.0))
            cell[n] = cx * G + cy
        order = np.argsort(cell, kind="mergesort")
        sorted_cells = cell[order]
        for n in range(N):
            px, py = pos[e, n, 0], pos[e, n, 1]
            cx, cy = cell[n] // G, cell[n] % G
            if used + N > cap:  # room for every robot of the env: grow
                cap = 2 * cap + N
                grown_ids, grown_d = np.empty(cap, np.int64), np.empty(cap, np.float32)
                grown_ids[:used], grown_d[:used] = out_ids[:used], out_d[:used]
                out_ids, out_d = grown_ids, grown_d
            k = 0
            for i in range(max(cx - 1, 0), min(cx + 2, G)):
                for j in range(max(cy - 1, 0), min(cy + 2, G)):
                    c = i * G + j
                    s = np.searchsorted(sorted_cells, c)
                    while s < N and sorted_cells[s] == c:
                        m = order[s]
                        s += 1
                        if m == n:
                            continue
                        dx = pos[e, m, 0] - px
                        dy = pos[e, m, 1] - py
                        d = np.sqrt(dx * dx + dy * dy)
                        if d <= r:  # insertion: nearest first, ties by robot id
                            h = used + k
                            while h > used and (out_d[h - 1] > d or (out_d[h - 1] == d and out_ids[h - 1] > m)):
                                out_d[h] = out_d[h - 1]
                                out_ids[h] = out_ids[h - 1]
                                h -= 1
                            out_d[h] = d
                            out_ids[h] = m
                            k += 1
            used += k
            offsets[e * N + n + 1] = used
    return out_ids, out_d, offsets


@_jit
def _to_rows(out_ids, out_d, offsets, ids, dist):
    """The flat lists as ``[E, N, K]`` rows, -1 / inf padded."""
    E, N, K = ids.shape
    for e in range(E):
        for n in range(N):
            a, b = offsets[e * N + n], offsets[e * N + n + 1]
            for h in range(K):
                if a + h < b:
                    ids[e, n, h] = out_ids[a + h]
                    dist[e, n, h] = out_d[a + h]
                else:
                    ids[e, n, h] = -1
                    dist[e, n, h] = _f32(np.inf)


def within_radius_kernel(pos: torch.Tensor, radius: float, extent: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`lamarl.sim.neighbours.within_radius` for float32 CPU positions: same arguments, same lists."""
    if pos.dtype != torch.float32 or pos.device.type != "cpu":
        raise TypeError("within_radius_kernel needs float32 positions on the CPU")
    E, N, _ = pos.shape
    G = max(1, int(2.0 * extent / (1.001 * radius + 1e-6)))  # the torch version's cells
    out_ids, out_d, offsets = _partner_lists(pos.detach().contiguous().numpy(), float(radius), float(extent), G)
    K = max(1, int(np.diff(offsets).max(initial=0)))
    ids = torch.empty(E, N, K, dtype=torch.long)
    dist = torch.empty(E, N, K, dtype=torch.float32)
    _to_rows(out_ids, out_d, offsets, ids.numpy(), dist.numpy())
    return ids, dist
