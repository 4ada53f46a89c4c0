"""Cell sensing as compiled CPU loops (numba): :func:`lamarl.tasks.sensing.sense_dense`'s and
:func:`~lamarl.tasks.sensing.sense_grid`'s results, bit for bit, in a pass or three per robot instead of some
forty tensor passes over ``[E, N, C]`` (dense) or ``[E, N, W]`` (the grid's window).

Distances are correctly rounded float32 roots of ``dx^2 + dy^2``, as :func:`lamarl.tasks.sensing.distance`
takes them, so that the kernels and the torch paths compare the very same numbers with every threshold.
The dense kernel does not even store them: it keeps one robot's squared distances at a time (storing
``[E, N, C]`` floats cost more than the arithmetic: a third of a step at 1024 envs, most of it the first
touch of fresh memory) and compares them with squared thresholds that are exactly equivalent
(:func:`squared_threshold`); the distances themselves are computed when a controller reads them. Thresholds are compared in float32, as torch compares a float32 tensor with a Python number.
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
from lamarl.tasks.sensing import CellLattice, CellSensing, Computed, SensingRule, window_centres

_f32 = np.float32


def squared_threshold(r: float) -> np.float32:
    """The float32 ``t`` for which ``sqrt(x) < r`` exactly when ``x < t``, for every float32 ``x`` (``r`` taken
    in float32, the root correctly rounded): the least ``x`` whose root reaches ``r``. It exists because a
    correctly rounded root never decreases; it lies within an ulp or two of ``r * r``."""
    r = _f32(r)
    if not r > 0:  # 0, negative or NaN: no root is below it
        return _f32(0.0)
    down, up = _f32(0.0), _f32(np.inf)
    with np.errstate(over="ignore"):  # r past sqrt(float32 max): r * r is inf, and so is the threshold
        t = r * r
    while t > 0 and np.sqrt(np.nextafter(t, down)) >= r:
        t = np.nextafter(t, down)
    while np.sqrt(t) < r:
        t = np.nextafter(t, up)
    return t


@_jit
def _distances(pos, cells, valid, out):
    """Every robot's correctly rounded distance to every cell, inf for a padded slot (``sense_dense``'s)."""
    E, N, C = out.shape
    for e in range(E):
        for n in range(N):
            px, py = pos[e, n, 0], pos[e, n, 1]
            for c in range(C):
                dx = cells[e, c, 0] - px
                dy = cells[e, c, 1] - py
                out[e, n, c] = np.sqrt(dx * dx + dy * dy) if valid[e, c] else _f32(np.inf)


@_jit
def _squared_row(x, y, ok, px, py, out):
    """One robot's squared distances to an env's cells (``x``, ``y`` contiguous), inf for a padded slot;
    returns whether one is NaN."""
    nan = False
    for c in range(out.shape[0]):
        dx = x[c] - px
        dy = y[c] - py
        v = dx * dx + dy * dy if ok[c] else _f32(np.inf)
        out[c] = v
        nan |= v != v
    return nan


@_jit
def _nearest(d2, nan):
    """The cell torch's ``min`` picks from the rounded roots of the squares ``d2``, and its root: the first
    NaN if there is one, else the first cell whose root equals the least root (a cell before the least
    square may round to the same root)."""
    C = d2.shape[0]
    if nan:
        for c in range(C):
            if d2[c] != d2[c]:
                return c, d2[c]
    if C == 0:
        return 0, _f32(np.inf)
    # squares are +0 or more, so their bits read as integers order them as their values do; with the cell
    # in the low half, one vectorised integer minimum gives the least square and its first cell
    bits = d2.view(np.int32)
    least = np.int64(bits[0]) << 32
    for c in range(C):
        least = min(least, (np.int64(bits[c]) << 32) | c)
    first = least & 0xFFFFFFFF
    root = np.sqrt(d2[first])
    near = d2[first] * _f32(1.0 + 2.0**-20)  # an equal root needs a square this close
    close = False
    for c in range(first):
        close |= d2[c] <= near
    if close:  # rare: an earlier square within a few ulps
        for c in range(first):
            if d2[c] <= near and np.sqrt(d2[c]) == root:
                return c, root
    return first, root


@_jit
def _list_set(mask, out):
    """The indices of ``mask``'s set bytes into ``out``, ascending; returns their count. Eight bytes are read
    as one word: a robot senses runs of consecutive cells (a shape's cells are numbered row by row), so most
    words are all clear or all set, and those take one test."""
    words = mask.view(np.uint64)
    every = np.uint64(0x0101010101010101)  # unsigned: numba compares uint64 with an int64 literal in float64
    k = 0
    for w in range(words.shape[0]):
        word = words[w]
        if word == np.uint64(0):
            continue
        base = 8 * w
        if word == every:
            for i in range(8):
                out[k + i] = base + i
            k += 8
        else:
            for i in range(8):
                out[k] = base + i
                k += mask[base + i]
    return k


@_jit
def _decide(
    pos, cells, valid, l_cell, t_avoid, t_sense, c_inside, official, keys, target, inside, occupied, obs_ids, free_ids,
    obs_mask, free_mask, obs_xy, free_xy,
):  # fmt: skip
    """Every decision of dense sensing from squared distances, never stored for more than a robot: a distance
    below a threshold is a square below :func:`squared_threshold`. The first pass finds each robot's nearest
    cell, marks occupancy and lists the cells it senses (:func:`_list_set`); the second keeps the unoccupied
    ones, without branches (every cell is written, the count moves when it qualifies)."""
    E, N, C = pos.shape[0], pos.shape[1], cells.shape[1]
    listed = np.empty(C + 1, np.int64)
    free = np.empty(C + 1, np.int64)
    score = np.empty(C, np.int64)
    sensed = np.empty((N, C + 1), np.int32)
    mask = np.zeros(8 * ((C + 7) // 8), np.uint8)  # its padding stays 0
    n_sensed = np.empty(N, np.int64)
    x, y, d2 = np.empty(C, _f32), np.empty(C, _f32), np.empty(C, _f32)
    for e in range(E):
        x[:] = cells[e, :, 0]
        y[:] = cells[e, :, 1]
        ok = valid[e]
        occ = occupied[e]
        occ[:] = False
        limit = c_inside * l_cell[e]
        for n in range(N):
            nan = _squared_row(x, y, ok, pos[e, n, 0], pos[e, n, 1], d2)
            target[e, n], root = _nearest(d2, nan)
            inside[e, n] = root < limit
            for c in range(C):  # apart from the list below, so that they are vectorised
                occ[c] |= d2[c] < t_avoid
                mask[c] = d2[c] < t_sense
            n_sensed[n] = _list_set(mask, sensed[n])
        for n in range(N):
            outside = (
                official and not inside[e, n]
            )  # outside the shape the authors' observation lists occupied cells too
            row, n_listed, n_free = sensed[n], 0, 0
            for j in range(n_sensed[n]):
                c = row[j]
                unoccupied = not occ[c]
                free[n_free] = c
                n_free += unoccupied
                listed[n_listed] = c
                n_listed += unoccupied or outside
            _list_cells(
                listed, n_listed, free, n_free, official, keys, cells, e, score,
                obs_ids[e, n], free_ids[e, n], obs_mask[e, n], free_mask[e, n], obs_xy[e, n], free_xy[e, n],
            )  # fmt: skip


@_jit
def _evenly_spaced(sel, k, out, mask):
    """The authors' pick into ``out`` [m] (and ``mask``, where it is set): all k candidates in order, or ranks
    round(j (k-1)/(m-1)) of them when k > m, in float32 with round-half-even, as torch.round computes them."""
    m = out.shape[0]
    if k > m:
        step = (_f32(k) - _f32(1.0)) / _f32(max(m - 1, 1))
        for j in range(m):
            out[j] = sel[min(int(np.rint(_f32(j) * step)), k - 1)]  # the rank is <= k - 1 by construction
        mask[:] = True
    else:
        for j in range(m):
            out[j] = sel[j] if j < k else -1
        mask[:k] = True
        mask[k:] = False


@_jit
def _list_cells(
    listed, n_listed, free, n_free, official, keys, cells, e, score, obs_row, free_row, obs_mask, free_mask, obs_xy,
    free_xy,
):  # fmt: skip
    """A robot's listed cells from its candidates (ascending cell ids): the authors' evenly spaced pick of
    ``listed`` and ``free``, or the paper's m free cells of highest random score, highest first; their masks,
    and their positions (0 where padded), which the task would otherwise compute from the ids."""
    if official:
        _evenly_spaced(listed, n_listed, obs_row, obs_mask)
        _evenly_spaced(free, n_free, free_row, free_mask)
        _positions(cells, e, free_row, free_xy)
    else:
        _by_key_descending(free, n_free, keys, e, score)
        for j in range(obs_row.shape[0]):
            obs_row[j] = free[score[j]] if j < n_free else -1
        k = min(n_free, obs_row.shape[0])
        obs_mask[:k] = True
        obs_mask[k:] = False
    _positions(cells, e, obs_row, obs_xy)


@_jit
def _positions(cells, e, ids, out):
    for j in range(ids.shape[0]):
        c = ids[j]
        out[j, 0] = cells[e, c, 0] if c >= 0 else _f32(0.0)
        out[j, 1] = cells[e, c, 1] if c >= 0 else _f32(0.0)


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


def _check(pos, cells, cell_valid, l_cell, rule: SensingRule, keys) -> None:
    """The kernels index without bounds checks: refuse what would make them read out of bounds (torch's
    paths broadcast, the kernels do not)."""
    E, C = pos.shape[0], cells.shape[1]
    if pos.dtype != torch.float32 or cells.dtype != torch.float32 or l_cell.dtype != torch.float32:
        raise TypeError("the sensing kernels compute in float32: pos, cells and l_cell must be float32")
    shapes = (tuple(pos.shape[2:]), tuple(cells.shape), tuple(cell_valid.shape), tuple(l_cell.shape))
    if pos.ndim != 3 or shapes != ((2,), (E, C, 2), (E, C), (E,)):
        raise ValueError(
            f"the sensing kernels need pos [E, N, 2], cells [E, C, 2], cell_valid [E, C] and l_cell [E], got "
            f"{tuple(pos.shape)}, {shapes[1]}, {shapes[2]}, {shapes[3]}"
        )
    if C == 0:
        raise ValueError("no cells to sense: cells has 0 slots")
    if rule.layout == "paper" and (
        keys is None or tuple(keys.shape) != (E, C) or keys.dtype != torch.int64 or bool((keys < 0).any())
    ):
        raise ValueError(f"the paper layout needs non-negative int64 keys of shape {(E, C)} (random_keys)")


def _keys(keys: torch.Tensor | None) -> np.ndarray:
    return keys.detach().contiguous().numpy() if keys is not None else np.zeros((1, 1), np.int64)


def _lists(E: int, N: int, m: int, official: bool) -> tuple[torch.Tensor, ...]:
    """The kernels' outputs for the listed cells: obs and free ids, masks and positions; the paper layout lists
    the free cells, so its free outputs are the obs ones."""
    obs_ids = torch.empty(E, N, m, dtype=torch.long)
    obs_mask = torch.empty(E, N, m, dtype=torch.bool)
    obs_xy = torch.empty(E, N, m, 2, dtype=torch.float32)
    if not official:
        return obs_ids, obs_ids, obs_mask, obs_mask, obs_xy, obs_xy
    free_ids = torch.empty(E, N, m, dtype=torch.long)
    free_mask = torch.empty(E, N, m, dtype=torch.bool)
    free_xy = torch.empty(E, N, m, 2, dtype=torch.float32)
    return obs_ids, free_ids, obs_mask, free_mask, obs_xy, free_xy


def sense_kernel(
    pos: torch.Tensor,
    cells: torch.Tensor,
    cell_valid: torch.Tensor,
    l_cell: torch.Tensor,
    rule: SensingRule,
    keys: torch.Tensor | None = None,
) -> CellSensing:
    """:func:`~lamarl.tasks.sensing.sense_dense` on CPU tensors, same arguments, same result. The distances
    (``window_dist``) are computed only when read, from copies of the positions and cells."""
    E, N, _ = pos.shape
    C, m = cells.shape[1], rule.n_hc
    _check(pos, cells, cell_valid, l_cell, rule, keys)
    as_np = lambda t: t.detach().contiguous().numpy()
    pos_np, cells_np, valid = as_np(pos), as_np(cells), as_np(cell_valid)
    target = torch.empty(E, N, dtype=torch.long)
    inside = torch.empty(E, N, dtype=torch.bool)
    occupied = torch.empty(E, C, dtype=torch.bool)
    official = rule.layout == "official"
    obs_ids, free_ids, obs_mask, free_mask, obs_xy, free_xy = _lists(E, N, m, official)
    _decide(
        pos_np, cells_np, valid, as_np(l_cell), squared_threshold(rule.r_avoid), squared_threshold(rule.r_sense),
        _f32(math.sqrt(2.0) / 2.0), official, _keys(keys),
        target.numpy(), inside.numpy(), occupied.numpy(), obs_ids.numpy(), free_ids.numpy(), obs_mask.numpy(),
        free_mask.numpy(), obs_xy.numpy(), free_xy.numpy(),
    )  # fmt: skip
    ids = torch.where(cell_valid, torch.arange(C), -1).unsqueeze(1).expand(E, N, C)  # a view, as sense_dense's
    distances = DenseDistances(pos_np.copy(), cells_np.copy(), valid.copy())  # the caller may change its own
    return CellSensing(
        target, inside, occupied, obs_ids, obs_mask, free_ids, free_mask, ids, distances, obs_xy, free_xy
    )


class DenseDistances:
    """Dense sensing's distances, computed when called, from copies of the positions and cells sensed."""

    def __init__(self, pos: np.ndarray, cells: np.ndarray, valid: np.ndarray) -> None:
        self.pos, self.cells, self.valid = pos, cells, valid

    def __call__(self) -> torch.Tensor:
        (E, N, _), C = self.pos.shape, self.cells.shape[1]
        d = torch.empty(E, N, C, dtype=torch.float32)
        _distances(self.pos, self.cells, self.valid, d.numpy())
        return d

    def merged(self, fresh: DenseDistances, idx: torch.Tensor) -> DenseDistances:
        """Still to be computed: the envs ``idx`` from ``fresh``'s copies (a partial reset)."""
        rows = idx.cpu().numpy()
        parts = []
        for mine, theirs in ((self.pos, fresh.pos), (self.cells, fresh.cells), (self.valid, fresh.valid)):
            part = mine.copy()
            part[rows] = theirs[rows]
            parts.append(part)
        return DenseDistances(*parts)


# ---------------------------------------------------------------------------------------------- grid
@_jit
def _window_distances(pos, centre, shape_index, lut, offsets, grid_world, ids, out):
    """Each robot's window: the cell id of every slot (-1 off the shape) and its distance (inf)."""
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
                    out[e, n, w] = np.sqrt(dx * dx + dy * dy)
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
def _boundary_distances(far, pos, cells, shape_index, boundary_ids, out):
    """Distances of the far robots, in (e, n) order, to their shape's boundary cells (inf padded)."""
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
                        out[row, b] = np.sqrt(dx * dx + dy * dy)
                    else:
                        out[row, b] = _f32(np.inf)
                row += 1


@_jit
def _window_decide(
    d, ids, centre, offsets, occupy_slots, shape_index, cells, cell_flat, cell_valid, boundary_ids, l_cell, r_avoid,
    r_sense, c_inside, official, keys, near_d, target, far, far_d, occ_grid, inside, occupied, obs_ids, free_ids,
    obs_mask, free_mask, obs_xy, free_xy,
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
            _list_cells(
                listed, n_listed, free, n_free, official, keys, cells, e, score,
                obs_ids[e, n], free_ids[e, n], obs_mask[e, n], free_mask[e, n], obs_xy[e, n], free_xy[e, n],
            )  # fmt: skip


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
    _check(pos, cells, cell_valid, l_cell, rule, keys)
    centre = window_centres(lattice, pos, l_cell, shape_index, cos, sin, offset)
    as_np = lambda t: t.detach().contiguous().numpy()
    W = lattice.offsets.numel()
    ids = torch.empty(E, N, W, dtype=torch.long)
    d = torch.empty(E, N, W, dtype=torch.float32)
    shape_np, centre_np, offsets_np = as_np(shape_index), as_np(centre), as_np(lattice.offsets)
    pos_np, cells_np, boundary_np = as_np(pos), as_np(cells), as_np(lattice.boundary_ids)
    _window_distances(
        pos_np, centre_np, shape_np, as_np(lattice.lut), offsets_np, as_np(grid_world), ids.numpy(), d.numpy()
    )
    near_d = torch.empty(E, N, dtype=torch.float32)
    target = torch.empty(E, N, dtype=torch.long)
    far = torch.empty(E, N, dtype=torch.bool)
    f32 = np.float32
    n_far = _window_nearest(d.numpy(), ids.numpy(), f32(rule.r_sense), near_d.numpy(), target.numpy(), far.numpy())
    far_d = torch.empty(n_far, boundary_np.shape[1], dtype=torch.float32)
    _boundary_distances(far.numpy(), pos_np, cells_np, shape_np, boundary_np, far_d.numpy())
    inside = torch.empty(E, N, dtype=torch.bool)
    occupied = torch.empty(E, C, dtype=torch.bool)
    official = rule.layout == "official"
    obs_ids, free_ids, obs_mask, free_mask, obs_xy, free_xy = _lists(E, N, m, official)
    _window_decide(
        d.numpy(), ids.numpy(), centre_np, offsets_np, as_np(lattice.occupy_slots), shape_np, cells_np,
        as_np(lattice.cell_flat), as_np(cell_valid), boundary_np, as_np(l_cell), f32(rule.r_avoid),
        f32(rule.r_sense), f32(math.sqrt(2.0) / 2.0), official, _keys(keys), near_d.numpy(), target.numpy(),
        far.numpy(), far_d.numpy(), np.zeros(grid_world.shape[1], np.bool_), inside.numpy(), occupied.numpy(),
        obs_ids.numpy(), free_ids.numpy(), obs_mask.numpy(), free_mask.numpy(), obs_xy.numpy(), free_xy.numpy(),
    )  # fmt: skip
    return CellSensing(
        target, inside, occupied, obs_ids, obs_mask, free_ids, free_mask, ids, Computed(d), obs_xy, free_xy
    )
