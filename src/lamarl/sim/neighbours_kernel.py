"""Robot pairs as compiled CPU loops (numba): the pair matrix, what perception reads off it (each robot's
neighbours and contacts), and the neighbour list of :func:`lamarl.sim.neighbours.within_radius`.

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
def _order_key(v, j, scratch):
    """``v``'s sort key: its bits as an integer once -0 is made +0 and a negative's magnitude bits are flipped
    (so integers order as the floats do), NaN the largest, the slot ``j`` in the low half to break ties."""
    scratch[0] = v + _f32(0.0)  # -0 + 0 is +0
    b = np.int64(scratch.view(np.int32)[0]) if v == v else np.int64(0x7FFFFFFF)
    if b < 0:
        b ^= 0x7FFFFFFF
    return (b << 32) | j


@_jit
def _rank_candidates(row, cand, m, k, key, slot, scratch):
    """The ``k`` least of ``row[cand[:m]]`` by rank into ``slot[:k]``: each candidate's rank is the count of
    keys below its own, with no branch to mispredict (faster than an insertion for a handful of them)."""
    for a in range(m):
        key[a] = _order_key(row[cand[a]], cand[a], scratch)
    for a in range(m):
        ka, rank = key[a], 0
        for b in range(m):
            rank += key[b] < ka
        slot[min(rank, k)] = cand[a]  # the ranks >= k land on slot k, unread


@_jit
def _insert_candidates(row, cand, m, k, slot, d):
    """The same by an insertion into ``k`` places (``d`` their values): ranks cost ``m^2``, this ``m k``."""
    filled = 0
    for a in range(m):
        j = cand[a]
        v = row[j]
        if filled < k:
            h = filled
            filled += 1
        elif _after(d[k - 1], v):
            h = k - 1
        else:
            continue
        while h > 0 and _after(d[h - 1], v):  # strict: an equal value stays after the earlier slot
            d[h] = d[h - 1]
            slot[h] = slot[h - 1]
            h -= 1
        d[h] = v
        slot[h] = j


@_jit
def neighbours_in_pair_matrix(pair, r_sense, contact, ids, mask, collide, n_pairs):
    """Everything the task reads off the pair matrix ``pair`` ``[E, N, N]``, in one pass over each row: each
    robot's neighbours within ``r_sense``, nearest first, ties by id, -1 padded (``ids`` / ``mask``
    ``[E, N, K]``, at most ``N - 1`` of them); whether it is closer than ``contact`` to another robot
    (``collide`` ``[E, N]``); and each env's count of such pairs (``n_pairs`` ``[E]``). Those within
    ``r_sense``, nearest first, are the first entries of a stable ascending sort of the row (NaN last): only
    they, usually a handful, are ranked. Thresholds compare in float32, as torch compares a float32 tensor
    with a Python number."""
    E, N, P = pair.shape
    K = ids.shape[2]
    if P != N or mask.shape != ids.shape or ids.shape[:2] != (E, N) or collide.shape != (E, N) or n_pairs.shape != (E,):
        raise ValueError("neighbours_in_pair_matrix: pair must be [E, N, N], ids and mask [E, N, K], collide [E, N]")
    k = max(min(K, N - 1), 0)
    r, c = _f32(r_sense), _f32(contact)
    cand, key, scratch = np.empty(N, np.int64), np.empty(N, np.int64), np.empty(1, _f32)
    slot, d = np.empty(k + 1, np.int64), np.empty(k + 1, _f32)
    for e in range(E):
        count = 0
        for n in range(N):
            row = pair[e, n]
            m, hit = 0, False
            for j in range(N):  # the candidates in slot order, without branches
                v = row[j]
                near = v < c
                hit |= near
                count += near and j > n
                cand[m] = j
                m += v < r
            collide[e, n] = hit
            if k == 0:  # no slot to fill (n_hn 0 or a lone robot)
                pass
            elif m <= 64:
                _rank_candidates(row, cand, m, k, key, slot, scratch)
            else:
                _insert_candidates(row, cand, m, k, slot, d)
            take = min(m, k)
            for h in range(K):
                ids[e, n, h] = slot[h] if h < take else -1
                mask[e, n, h] = h < take
        n_pairs[e] = count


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
