"""Robot pairs as compiled CPU loops (numba): the pair matrix, its nearest partners, and the neighbour list
of :func:`lamarl.sim.neighbours.within_radius`.

The list: a sort buckets the robots into the same square cells the torch version uses (sides a little
wider than the radius); each robot's candidates are the robots of its 3 x 3 block; their distances' roots
are correctly rounded, as the torch version's (:mod:`lamarl.sim.distance`: a distance compared with the
radius must be the same number in both versions); an insertion sort keeps those within the radius,
nearest first, ties by robot id. The torch version needs an argsort, two binary searches and two sorts
over ``[E, N, 9 M]`` candidates (``M`` the fullest cell's count); this is two passes over the candidates.
``tests/test_neighbours.py`` checks that both give the same lists.
"""

from __future__ import annotations

import numpy as np
import torch

from lamarl.jit import jit as _jit

_f32 = np.float32


@_jit
def pair_matrix(pos, out):
    """Robot-robot distances ``[E, N, N]`` into ``out``, inf on the diagonal (for
    :func:`lamarl.sim.neighbours.pair_distances`; float32 products and sum, as torch's, a correct root)."""
    E, N, _ = pos.shape
    for e in range(E):
        for i in range(N):
            px, py = pos[e, i, 0], pos[e, i, 1]
            for j in range(N):
                dx = px - pos[e, j, 0]
                dy = py - pos[e, j, 1]
                out[e, i, j] = np.sqrt(dx * dx + dy * dy) if j != i else _f32(np.inf)


@_jit
def _after(a, b):
    """Whether ``a`` ranks after ``b`` ascending, NaN last (torch's sort order)."""
    return a > b or (a != a and b == b)


@_jit
def _insert_nearest(row, d, ids):
    """``row``'s least ``K`` entries into ``d`` / ``ids``: an insertion into ``K`` places."""
    K, m = d.shape[0], 0
    for j in range(row.shape[0]):
        v = row[j]
        if m < K:
            h = m
            m += 1
        elif _after(d[K - 1], v):
            h = K - 1
        else:
            continue
        while h > 0 and _after(d[h - 1], v):
            d[h] = d[h - 1]
            ids[h] = ids[h - 1]
            h -= 1
        d[h] = v
        ids[h] = j


@_jit
def _rank_nearest(row, d, ids, key, slot, scratch):
    """The same by ranks: each entry's rank is the count of entries before it, with no branch to mispredict
    (1.5x faster than the insertion for rows of 30). A float's bits, read as an integer, order it as its
    value once -0 is made +0 and a negative's magnitude bits are flipped; NaN is made the largest, and the
    slot in the low half breaks ties."""
    P, K = row.shape[0], d.shape[0]
    bits = scratch.view(np.int32)
    for j in range(P):
        v = row[j]
        scratch[0] = v + _f32(0.0)  # -0 + 0 is +0
        b = np.int64(bits[0]) if v == v else np.int64(0x7FFFFFFF)
        if b < 0:
            b ^= 0x7FFFFFFF
        key[j] = (b << 32) | j
    for j in range(P):
        kj, r = key[j], 0
        for i in range(P):
            r += key[i] < kj
        slot[min(r, K)] = j  # the ranks >= K land on slot K, unread
    for h in range(K):
        d[h] = row[slot[h]]
        ids[h] = slot[h]


@_jit
def nearest_in_rows(pair, out_dist, out_ids):
    """The ``K <= P`` least entries of each row of ``pair`` ``[E, N, P]``, least first, ties (-0 and +0 too)
    by slot, NaN last (a stable ascending sort's first ``K``), into ``out_dist`` /
    ``out_ids`` ``[E, N, K]``. torch's top-k sorts, and has no tie rule."""
    E, N, P = pair.shape
    K = out_dist.shape[2]
    if K > P or out_ids.shape != out_dist.shape or out_dist.shape[:2] != (E, N):
        raise ValueError("nearest_in_rows: the outputs must be [E, N, K] with K <= P")
    key, slot, scratch = np.empty(P, np.int64), np.empty(K + 1, np.int64), np.empty(1, _f32)
    for e in range(E):
        for n in range(N):
            if P <= 64:  # ranks cost P^2: short rows only
                _rank_nearest(pair[e, n], out_dist[e, n], out_ids[e, n], key, slot, scratch)
            else:
                _insert_nearest(pair[e, n], out_dist[e, n], out_ids[e, n])


@_jit
def _candidates(pos, extent, G):
    """Each robot's candidates, the other robots of its 3 x 3 block of cells, as flat ids and squared
    distances with per-robot offsets [E*N+1]. Robots are sorted by cell, and each cell of a block is found
    by binary search, so memory grows with the robots and their candidates, not with the cells."""
    E, N, _ = pos.shape
    side = 2.0 * extent / G
    cell = np.empty(N, np.int64)
    offsets = np.zeros(E * N + 1, np.int64)
    cap = max(64, 16 * E * N)
    out_ids = np.empty(cap, np.int64)
    out_sq = np.empty(cap, np.float32)
    used = 0
    for e in range(E):
        for n in range(N):
            fx = np.floor((np.float64(pos[e, n, 0]) + extent) / side)
            fy = np.floor((np.float64(pos[e, n, 1]) + extent) / side)
            cx = 0 if fx != fx else int(min(max(fx, 0.0), G - 1.0))  # NaN: any cell; its distances are NaN
            cy = 0 if fy != fy else int(min(max(fy, 0.0), G - 1.0))
            cell[n] = cx * G + cy
        order = np.argsort(cell, kind="mergesort")
        sorted_cells = cell[order]
        for n in range(N):
            if used + N > cap:  # room for every robot of the env: grow
                cap = 2 * cap + N
                grown_ids, grown_sq = np.empty(cap, np.int64), np.empty(cap, np.float32)
                grown_ids[:used], grown_sq[:used] = out_ids[:used], out_sq[:used]
                out_ids, out_sq = grown_ids, grown_sq
            px, py = pos[e, n, 0], pos[e, n, 1]
            cx, cy = cell[n] // G, cell[n] % G
            for i in range(max(cx - 1, 0), min(cx + 2, G)):
                for j in range(max(cy - 1, 0), min(cy + 2, G)):
                    c = i * G + j
                    k = np.searchsorted(sorted_cells, c)
                    while k < N and sorted_cells[k] == c:
                        m = order[k]
                        k += 1
                        if m != n:
                            dx = pos[e, m, 0] - px
                            dy = pos[e, m, 1] - py
                            out_ids[used] = m
                            out_sq[used] = dx * dx + dy * dy
                            used += 1
            offsets[e * N + n + 1] = used
    return out_ids[:used], out_sq[:used], offsets


@_jit
def _keep_nearest_first(ids, dist, offsets, radius):
    """In each robot's segment, the candidates within ``radius`` (finite distances), moved to its front
    nearest first, ties by robot id; returns their counts [E*N]."""
    r = _f32(radius)
    kept = np.zeros(offsets.shape[0] - 1, np.int64)
    for row in range(kept.shape[0]):
        a, b = offsets[row], offsets[row + 1]
        k = 0
        for s in range(a, b):
            d, m = dist[s], ids[s]
            if d <= r and d < np.inf:  # insertion: nearest first, ties by robot id
                h = a + k
                while h > a and (dist[h - 1] > d or (dist[h - 1] == d and ids[h - 1] > m)):
                    dist[h] = dist[h - 1]
                    ids[h] = ids[h - 1]
                    h -= 1
                dist[h] = d
                ids[h] = m
                k += 1
        kept[row] = k
    return kept


@_jit
def _to_rows(ids, dist, offsets, kept, out_ids, out_dist):
    """The kept candidates as ``[E, N, K]`` rows, -1 / inf padded."""
    E, N, K = out_ids.shape
    for e in range(E):
        for n in range(N):
            a, k = offsets[e * N + n], kept[e * N + n]
            for h in range(K):
                out_ids[e, n, h] = ids[a + h] if h < k else -1
                out_dist[e, n, h] = dist[a + h] if h < k else _f32(np.inf)


def within_radius_kernel(pos: torch.Tensor, radius: float, extent: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`lamarl.sim.neighbours.within_radius` for float32 CPU positions: same arguments, same lists."""
    if pos.dtype != torch.float32 or pos.device.type != "cpu":
        raise TypeError("within_radius_kernel needs float32 positions on the CPU")
    if not extent > 0:
        raise ValueError(f"extent must be > 0, got {extent}")
    E, N, _ = pos.shape
    G = max(1, int(2.0 * extent / (1.001 * radius + 1e-6)))  # the torch version's cells
    ids, sq, offsets = _candidates(pos.detach().contiguous().numpy(), float(extent), G)
    dist = np.sqrt(sq)  # correctly rounded, as the torch version's (lamarl.sim.distance)
    kept = _keep_nearest_first(ids, dist, offsets, float(radius))
    K = max(1, int(kept.max(initial=0)))
    out_ids = torch.empty(E, N, K, dtype=torch.long)
    out_dist = torch.empty(E, N, K, dtype=torch.float32)
    _to_rows(ids, dist, offsets, kept, out_ids.numpy(), out_dist.numpy())
    return out_ids, out_dist
