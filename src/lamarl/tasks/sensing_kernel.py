"""Dense cell sensing as compiled CPU loops (numba): :func:`lamarl.tasks.sensing.sense_dense`'s result, bit
for bit, in one pass per robot instead of some forty tensor passes over ``[E, N, C]``.

Two kernels and one torch call between them. The first writes squared distances; ``torch.sqrt`` turns them
into distances, so that they are the very numbers torch computes for the dense path (torch's vectorised
square root and a scalar one can differ in the last bit). The second makes every decision from those
distances: nearest cell, inside, occupancy, and the listed cells of both layouts. Thresholds are compared
in float32, as torch compares a float32 tensor with a Python number. ``tests/test_sensing.py`` checks the
equality on random rollouts of both layouts.

numba compiles the kernels on first use (a few seconds; cached on disk after that). The task imports this
module only when it senses with it (``sensing="kernel"``, or ``"auto"`` on CPU where numba is installed).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from lamarl.tasks.sensing import CellSensing, SensingRule

_f32 = np.float32


def _jit(function):
    """Compiled, cached on disk where numba finds a writable place (next to this file, ~/.cache, or
    NUMBA_CACHE_DIR); compiled in memory where it finds none (a read-only install without a home)."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(nogil=True)(function)


@_jit
def _squared_distances(pos, cells, valid, out):
    E, N, C = out.shape
    for e in range(E):
        for n in range(N):
            px, py = pos[e, n, 0], pos[e, n, 1]
            for c in range(C):
                if valid[e, c]:
                    dx = cells[e, c, 0] - px
                    dy = cells[e, c, 1] - py
                    out[e, n, c] = dx * dx + dy * dy
                else:
                    out[e, n, c] = _f32(np.inf)


@_jit
def _evenly_spaced(sel, k, out):
    """The authors' pick into ``out`` [m]: all k candidates in order, or ranks round(j (k-1)/(m-1)) of them
    when k > m, in float32 with round-half-even, as torch.round computes them."""
    m = out.shape[0]
    if k > m:
        step = (_f32(k) - _f32(1.0)) / _f32(max(m - 1, 1))
        for j in range(m):
            out[j] = sel[min(int(np.rint(_f32(j) * step)), k - 1)]  # the rank is <= k - 1 by construction
    else:
        for j in range(m):
            out[j] = sel[j] if j < k else -1


@_jit
def _decide(d, l_cell, r_avoid, r_sense, c_inside, official, keys, target, inside, occupied, obs_ids, free_ids):
    E, N, C = d.shape
    m = obs_ids.shape[2]
    listed = np.empty(C, np.int64)
    free = np.empty(C, np.int64)
    score = np.empty(C, np.int64)
    for e in range(E):
        occupied[e, :] = False
        limit = c_inside * l_cell[e]
        for n in range(N):
            best, best_c = _f32(np.inf), 0
            for c in range(C):
                v = d[e, n, c]
                if v < r_avoid:
                    occupied[e, c] = True
                if v < best or (v != v and best == best):  # the first minimum, or the first NaN, as torch's
                    best, best_c = v, c
            target[e, n] = best_c
            inside[e, n] = best < limit
        for n in range(N):
            n_listed = n_free = 0
            outside = official and not inside[e, n]
            for c in range(C):
                if d[e, n, c] < r_sense:
                    if not occupied[e, c]:
                        free[n_free] = c
                        n_free += 1
                        listed[n_listed] = c
                        n_listed += 1
                    elif outside:  # outside the shape the authors' observation lists occupied cells too
                        listed[n_listed] = c
                        n_listed += 1
            if official:
                _evenly_spaced(listed, n_listed, obs_ids[e, n])
                _evenly_spaced(free, n_free, free_ids[e, n])
            else:  # the paper's: the m free cells of highest random score, highest first
                for j in range(n_free):
                    score[j] = -keys[e, free[j]]
                order = np.argsort(score[:n_free])  # scores are distinct: no tie to break
                for j in range(m):
                    obs_ids[e, n, j] = free[order[j]] if j < n_free else -1


def sense_kernel(
    pos: torch.Tensor,
    cells: torch.Tensor,
    cell_valid: torch.Tensor,
    l_cell: torch.Tensor,
    rule: SensingRule,
    keys: torch.Tensor | None = None,
) -> CellSensing:
    """:func:`~lamarl.tasks.sensing.sense_dense` on CPU tensors, same arguments, same result."""
    E, N, _ = pos.shape
    C, m = cells.shape[1], rule.n_hc
    if pos.dtype != torch.float32 or cells.dtype != torch.float32 or l_cell.dtype != torch.float32:
        raise TypeError("sense_kernel computes in float32: pos, cells and l_cell must be float32")
    if rule.layout == "paper" and (keys is None or tuple(keys.shape) != (E, C) or keys.dtype != torch.int64):
        raise ValueError(f"the paper layout needs int64 keys of shape {(E, C)} (random_keys)")  # no bounds checks
    as_np = lambda t: t.detach().contiguous().numpy()
    valid = as_np(cell_valid)
    d = torch.empty(E, N, C, dtype=torch.float32)
    _squared_distances(as_np(pos), as_np(cells), valid, d.numpy())
    torch.sqrt_(d)
    target = torch.empty(E, N, dtype=torch.long)
    inside = torch.empty(E, N, dtype=torch.bool)
    occupied = torch.empty(E, C, dtype=torch.bool)
    obs_ids = torch.empty(E, N, m, dtype=torch.long)
    official = rule.layout == "official"
    free_ids = torch.empty(E, N, m, dtype=torch.long) if official else obs_ids
    f32 = np.float32
    _decide(
        d.numpy(), as_np(l_cell), f32(rule.r_avoid), f32(rule.r_sense), f32(math.sqrt(2.0) / 2.0), official,
        as_np(keys) if keys is not None else np.zeros((1, 1), np.int64),
        target.numpy(), inside.numpy(), occupied.numpy(), obs_ids.numpy(), free_ids.numpy(),
    )  # fmt: skip
    ids = torch.where(cell_valid, torch.arange(C), -1).unsqueeze(1).expand(E, N, C)  # a view, as sense_dense's
    obs_mask = obs_ids >= 0
    free_mask = free_ids >= 0 if official else obs_mask
    return CellSensing(target, inside, occupied, obs_ids, obs_mask, free_ids, free_mask, ids, d)
