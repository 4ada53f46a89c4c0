"""Cell sensing as compiled CPU loops (numba): :func:`lamarl.tasks.sensing.sense_dense`'s and
:func:`~lamarl.tasks.sensing.sense_grid`'s results, bit for bit, in a pass or three per robot instead of some
forty tensor passes over ``[E, N, C]`` (dense) or ``[E, N, W]`` (the grid's window).

The loops leave square roots to torch: one kernel writes squared distances, ``torch.sqrt_`` turns them into
distances, so that they are the very numbers the torch paths compute (torch's float32 square root is not
always correctly rounded, numba's is: they differ in the last bit for about 1 value in 200), and the next
kernel makes every decision from them: nearest cell, inside, occupancy, and the listed cells of
both layouts. Thresholds are compared in float32, as torch compares a float32 tensor with a Python number.
``tests/test_sensing.py`` checks the equality on random rollouts of both layouts.

numba compiles the kernels on first use (a few seconds; cached on disk after that). The task imports this
module only when it senses with it (``sensing="kernel"`` or ``"grid-kernel"``, or ``"auto"`` on CPU where
numba is installed).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from lamarl.jit import jit as _jit
from lamarl.tasks.sensing import CellLattice, CellSensing, SensingRule, window_centres

_f32 = np.float32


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
            _list_cells(listed, n_listed, free, n_free, official, keys, e, score, obs_ids[e, n], free_ids[e, n])


@_jit
def _list_cells(listed, n_listed, free, n_free, official, keys, e, score, obs_row, free_row):
    """A robot's listed cells from its candidates (ascending cell ids): the authors' evenly spaced pick of
    ``listed`` and ``free``, or the paper's m free cells of highest random score, highest first."""
    if official:
        _evenly_spaced(listed, n_listed, obs_row)
        _evenly_spaced(free, n_free, free_row)
        return
    _by_key_descending(free, n_free, keys, e, score)
    for j in range(obs_row.shape[0]):
        obs_row[j] = free[score[j]] if j < n_free else -1


@_jit
def _by_key_descending(cells, n, keys, e, order):
    """``order[:n]``: the indices into ``cells[:n]`` by descending key (keys are distinct: no tie to break).

    A bucket sort, 2-3x faster than an argsort for the ~150 cells a robot senses: the keys are spread
    uniformly (random_keys), so each of >= 2n buckets over their range holds about one, and an insertion sort
    finishes the buckets' order. Any monotone bucketing gives the same order; only the speed needs
    uniformity."""
    if n == 0:
        return
    lo = hi = keys[e, cells[0]]
    for j in range(n):
        k = keys[e, cells[j]]
        lo = min(lo, k)
        hi = max(hi, k)
    nb = 1
    while nb < 2 * n:
        nb <<= 1
    counts = np.zeros(nb + 1, np.int64)
    bucket = np.empty(n, np.int64)
    span = float(hi - lo) + 1.0  # float division is monotone in the key, and (k - lo) / span < 1
    for j in range(n):
        q = nb - 1 - min(int((keys[e, cells[j]] - lo) / span * nb), nb - 1)  # the highest keys first
        bucket[j] = q
        counts[q + 1] += 1
    for q in range(nb):
        counts[q + 1] += counts[q]
    for j in range(n):
        q = bucket[j]
        order[counts[q]] = j
        counts[q] += 1
    for i in range(1, n):
        x = order[i]
        kx = keys[e, cells[x]]
        j = i - 1
        while j >= 0 and keys[e, cells[order[j]]] < kx:
            order[j + 1] = order[j]
            j -= 1
        order[j + 1] = x


def _check(pos, cells, l_cell, rule: SensingRule, keys) -> None:
    """The kernels index without bounds checks: refuse what would make them read out of bounds."""
    E, C = pos.shape[0], cells.shape[1]
    if pos.dtype != torch.float32 or cells.dtype != torch.float32 or l_cell.dtype != torch.float32:
        raise TypeError("the sensing kernels compute in float32: pos, cells and l_cell must be float32")
    if rule.layout == "paper" and (
        keys is None or tuple(keys.shape) != (E, C) or keys.dtype != torch.int64 or bool((keys < 0).any())
    ):
        raise ValueError(f"the paper layout needs non-negative int64 keys of shape {(E, C)} (random_keys)")


def _keys(keys: torch.Tensor | None) -> np.ndarray:
    return keys.detach().contiguous().numpy() if keys is not None else np.zeros((1, 1), np.int64)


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
    _check(pos, cells, l_cell, rule, keys)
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
        _keys(keys),
        target.numpy(), inside.numpy(), occupied.numpy(), obs_ids.numpy(), free_ids.numpy(),
    )  # fmt: skip
    ids = torch.where(cell_valid, torch.arange(C), -1).unsqueeze(1).expand(E, N, C)  # a view, as sense_dense's
    obs_mask = obs_ids >= 0
    free_mask = free_ids >= 0 if official else obs_mask
    return CellSensing(target, inside, occupied, obs_ids, obs_mask, free_ids, free_mask, ids, d)


# ---------------------------------------------------------------------------------------------- grid
@_jit
def _window_squared(pos, centre, shape_index, lut, offsets, grid_world, ids, out):
    """Each robot's window: the cell id of every slot (-1 off the shape) and its squared distance (inf)."""
    E, N, W = out.shape
    for e in range(E):
        s = shape_index[e]
        for n in range(N):
            px, py = pos[e, n, 0], pos[e, n, 1]
            for w in range(W):
                flat = centre[e, n] + offsets[w]
                c = lut[s, flat]
                ids[e, n, w] = c
                if c >= 0:
                    dx = grid_world[e, flat, 0] - px
                    dy = grid_world[e, flat, 1] - py
                    out[e, n, w] = dx * dx + dy * dy
                else:
                    out[e, n, w] = _f32(np.inf)


@_jit
def _window_nearest(d, ids, r_sense, near_d, target, far):
    """The nearest cell in each robot's window; returns how many robots sense no cell (``far``)."""
    E, N, W = d.shape
    n_far = 0
    for e in range(E):
        for n in range(N):
            best, slot = _f32(np.inf), 0
            for w in range(W):
                v = d[e, n, w]
                if v < best or (v != v and best == best):  # the first minimum, or the first NaN, as torch's
                    best, slot = v, w
            near_d[e, n] = best
            target[e, n] = ids[e, n, slot]
            far[e, n] = best >= r_sense
            n_far += far[e, n]
    return n_far


@_jit
def _boundary_squared(far, pos, cells, shape_index, boundary_ids, out):
    """Squared distances of the far robots, in (e, n) order, to their shape's boundary cells (inf padded)."""
    E, N = far.shape
    row = 0
    for e in range(E):
        s = shape_index[e]
        for n in range(N):
            if far[e, n]:
                px, py = pos[e, n, 0], pos[e, n, 1]
                for b in range(boundary_ids.shape[1]):
                    c = boundary_ids[s, b]
                    if c >= 0:
                        dx = cells[e, c, 0] - px
                        dy = cells[e, c, 1] - py
                        out[row, b] = dx * dx + dy * dy
                    else:
                        out[row, b] = _f32(np.inf)
                row += 1


@_jit
def _window_decide(
    d, ids, centre, offsets, occupy_slots, shape_index, cell_flat, cell_valid, boundary_ids, l_cell, r_avoid,
    r_sense, c_inside, official, keys, near_d, target, far, far_d, occ_grid, inside, occupied, obs_ids, free_ids,
):  # fmt: skip
    """Boundary nearest cells for the far robots, inside, occupancy (scattered from each robot's occupancy
    slots onto the env's lattice ``occ_grid``) and the listed cells, from the window distances ``d``."""
    E, N, W = d.shape
    listed = np.empty(W, np.int64)
    free = np.empty(W, np.int64)
    score = np.empty(W, np.int64)
    row = 0
    for e in range(E):
        s = shape_index[e]
        limit = c_inside * l_cell[e]
        occ_grid[:] = False
        for n in range(N):
            if far[e, n]:  # the nearest boundary cell, the first of equals
                best, slot = _f32(np.inf), 0
                for b in range(far_d.shape[1]):
                    if far_d[row, b] < best:
                        best, slot = far_d[row, b], b
                near_d[e, n] = best
                target[e, n] = boundary_ids[s, slot]
                row += 1
            inside[e, n] = near_d[e, n] < limit
            for k in occupy_slots:
                if d[e, n, k] < r_avoid:
                    occ_grid[centre[e, n] + offsets[k]] = True
        for c in range(cell_flat.shape[1]):
            occupied[e, c] = occ_grid[cell_flat[s, c]] and cell_valid[e, c]
        for n in range(N):
            n_listed = n_free = 0
            outside = official and not inside[e, n]
            for w in range(W):
                if d[e, n, w] < r_sense:
                    c = ids[e, n, w]
                    if not occ_grid[centre[e, n] + offsets[w]]:
                        free[n_free] = c
                        n_free += 1
                        listed[n_listed] = c
                        n_listed += 1
                    elif outside:
                        listed[n_listed] = c
                        n_listed += 1
            _list_cells(listed, n_listed, free, n_free, official, keys, e, score, obs_ids[e, n], free_ids[e, n])


def sense_grid_kernel(
    lattice: CellLattice,
    pos: torch.Tensor,
    grid_world: torch.Tensor,
    cells: torch.Tensor,
    cell_valid: torch.Tensor,
    l_cell: torch.Tensor,
    shape_index: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    offset: torch.Tensor,
    rule: SensingRule,
    keys: torch.Tensor | None = None,
) -> CellSensing:
    """:func:`~lamarl.tasks.sensing.sense_grid` on CPU tensors, same arguments, same result: the window's
    centres in torch (the same float32 rounding), everything after in compiled passes."""
    E, N, _ = pos.shape
    C, m = cells.shape[1], rule.n_hc
    _check(pos, cells, l_cell, rule, keys)
    centre = window_centres(lattice, pos, l_cell, shape_index, cos, sin, offset)
    as_np = lambda t: t.detach().contiguous().numpy()
    W = lattice.offsets.numel()
    ids = torch.empty(E, N, W, dtype=torch.long)
    d = torch.empty(E, N, W, dtype=torch.float32)
    shape_np, centre_np, offsets_np = as_np(shape_index), as_np(centre), as_np(lattice.offsets)
    pos_np, cells_np, boundary_np = as_np(pos), as_np(cells), as_np(lattice.boundary_ids)
    _window_squared(
        pos_np, centre_np, shape_np, as_np(lattice.lut), offsets_np, as_np(grid_world), ids.numpy(), d.numpy()
    )
    torch.sqrt_(d)
    near_d = torch.empty(E, N, dtype=torch.float32)
    target = torch.empty(E, N, dtype=torch.long)
    far = torch.empty(E, N, dtype=torch.bool)
    f32 = np.float32
    n_far = _window_nearest(d.numpy(), ids.numpy(), f32(rule.r_sense), near_d.numpy(), target.numpy(), far.numpy())
    far_d = torch.empty(n_far, boundary_np.shape[1], dtype=torch.float32)
    _boundary_squared(far.numpy(), pos_np, cells_np, shape_np, boundary_np, far_d.numpy())
    torch.sqrt_(far_d)
    inside = torch.empty(E, N, dtype=torch.bool)
    occupied = torch.empty(E, C, dtype=torch.bool)
    obs_ids = torch.empty(E, N, m, dtype=torch.long)
    official = rule.layout == "official"
    free_ids = torch.empty(E, N, m, dtype=torch.long) if official else obs_ids
    _window_decide(
        d.numpy(), ids.numpy(), centre_np, offsets_np, as_np(lattice.occupy_slots), shape_np,
        as_np(lattice.cell_flat), as_np(cell_valid), boundary_np, as_np(l_cell), f32(rule.r_avoid),
        f32(rule.r_sense), f32(math.sqrt(2.0) / 2.0), official, _keys(keys), near_d.numpy(), target.numpy(),
        far.numpy(), far_d.numpy(), np.zeros(grid_world.shape[1], np.bool_), inside.numpy(), occupied.numpy(),
        obs_ids.numpy(), free_ids.numpy(),
    )  # fmt: skip
    obs_mask = obs_ids >= 0
    free_mask = free_ids >= 0 if official else obs_mask
    return CellSensing(target, inside, occupied, obs_ids, obs_mask, free_ids, free_mask, ids, d)
