"""What each robot senses of the target region: its nearest cell, whether it is inside, which cells are
occupied, and which sensed cells it lists (the assembly task's perception of cells).

Two implementations with equal results, bit for bit (``tests/test_sensing.py`` compares them on random
states, partial resets and shape switches included):

* :func:`sense_dense` tests every robot against every cell, ``[E, N, C]`` work. It is the specification,
  and it serves any set of cells (:meth:`AssemblyTask.set_cells <lamarl.tasks.assembly.AssemblyTask.set_cells>`).
* :func:`sense_grid` (the default) uses what the task's shapes are: the centres of a square lattice, rotated
  and shifted with the shape. Every cell within ``r_sense`` of a robot lies in a fixed window of lattice
  offsets around the robot's own lattice position, so a robot tests a fixed number of slots (170-190 at the
  default sizes), however large the shape; occupancy is scattered from each robot to the few cells within
  ``r_avoid``; and a robot that senses no cell finds its nearest one among the shape's boundary cells (the
  nearest cell of a point further than a cell from the shape always is one: an interior cell has a closer
  neighbour). Its cost grows with the robots, not with the robots times the cells.

A third, :func:`lamarl.tasks.sensing_kernel.sense_kernel`, computes :func:`sense_dense`'s result in compiled
CPU loops (numba), one pass per robot; it is the default at the default sizes on CPU.

Both measure distances the same way, in the world frame (:func:`distance`), and both list cells in
ascending cell order: the window is traversed in raster order, which is the cells' order (a shape's cells
are numbered row by row, :func:`lamarl.shapes.region_from_mask`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import cached_property

import numpy as np
import torch

from lamarl.errors import ShapeError
from lamarl.shapes import Region
from lamarl.sim.distance import root

# A robot's lattice position is computed in float32 from world coordinates; the window covers every cell
# whose lattice offset could be within r_sense, with this many cells to spare for that rounding.
_SLACK = 0.01


class Computed:
    """The window distances of a path that computed them anyway: a callable that returns them. A class, not
    a closure, so that a task holding it pickles and deep-copies with its own copy of them."""

    def __init__(self, distances: torch.Tensor) -> None:
        self.distances = distances

    def __call__(self) -> torch.Tensor:
        return self.distances

    def merged(self, fresh: Callable[[], torch.Tensor], idx: torch.Tensor) -> Computed:
        """These distances with the rows ``idx`` (envs) taken from ``fresh``'s (a partial reset)."""
        self.distances[idx] = fresh()[idx]
        return Computed(self.distances)


def merge_window_distances(kept, fresh, idx: torch.Tensor):
    """The window distances of a perception whose envs ``idx`` were perceived again: ``kept``'s rows with
    those of ``fresh``; without computing them where both are still to be computed alike."""
    if type(kept) is type(fresh) and hasattr(kept, "merged"):
        return kept.merged(fresh, idx)
    distances = kept().clone()
    distances[idx] = fresh()[idx]
    return Computed(distances)


@dataclass(frozen=True)
class CellSensing:
    """Per robot: nearest cell, inside or not, the listed cells; per env: occupancy. ``M = n_hc``."""

    target_id: torch.Tensor  # [E, N] long, the nearest cell
    in_region: torch.Tensor  # [E, N] bool, nearest cell within half a cell diagonal
    occupied: torch.Tensor  # [E, C] bool, some robot within r_avoid of the cell
    obs_ids: torch.Tensor  # [E, N, M] long, cells listed in the observation, -1 padded
    obs_mask: torch.Tensor  # [E, N, M] bool
    free_ids: torch.Tensor  # [E, N, M] long, unoccupied sensed cells, -1 padded
    free_mask: torch.Tensor  # [E, N, M] bool
    window_ids: torch.Tensor  # [E, N, W] long, the cells tested (all within r_sense among them), -1 padded
    window_distances: Callable[[], torch.Tensor]  # gives window_dist (the compiled dense path computes it then)
    obs_xy: torch.Tensor | None = None  # [E, N, M, 2] positions of obs_ids (0 where padded), where computed
    free_xy: torch.Tensor | None = None  # [E, N, M, 2] positions of free_ids, likewise

    @cached_property
    def window_dist(self) -> torch.Tensor:
        """``[E, N, W]`` the tested cells' distances, inf where padded; computed on first read."""
        return self.window_distances()

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every field by name, ``window_dist`` (computed) in place of the function that computes it."""
        out = {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name not in ("window_distances", "obs_xy", "free_xy")
        }
        return {**out, "window_dist": self.window_dist}


@dataclass(frozen=True)
class SensingRule:
    """The task's sensing constants, shared by both implementations."""

    r_avoid: float  # a cell is occupied by a robot closer than this (m)
    r_sense: float  # a robot senses cells closer than this (m)
    layout: str  # "official" or "paper": which cells the observation lists, and how they are picked
    n_hc: int  # cells listed per robot


def distance(px: torch.Tensor, py: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor) -> torch.Tensor:
    """Euclidean distance from robots to cells, broadcast; one formula for every implementation, so that
    they agree to the last bit (``torch.cdist`` switches to a matrix-product form on large inputs), the root
    correctly rounded (:mod:`lamarl.sim.distance`)."""
    dx, dy = cx - px, cy - py
    return root(dx * dx + dy * dy)


def random_keys(generator: torch.Generator, n_envs: int, n_cells: int, device: torch.device) -> torch.Tensor:
    """``[E, C]`` distinct int64 scores per cell and step for the paper layout's random pick: a random key
    times C plus the cell id, so no two cells tie and the pick is the same whichever cells are scanned."""
    keys = torch.randint(0, 2**31 - 1, (n_envs, n_cells), generator=generator, device=device)
    return keys * n_cells + torch.arange(n_cells, device=device)


# ---------------------------------------------------------------------------------------------- picks
def _evenly_spaced(valid: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The authors' pick, as slot indices into ``valid`` [E, N, S]: all valid slots in order, or ranks
    round(k (n-1)/(m-1)) of them when there are n > m."""
    E, N, S = valid.shape
    if m == 0:
        return valid.new_zeros(E, N, 0, dtype=torch.long), valid.new_zeros(E, N, 0)
    # int32 counts (exact below 2^31 slots) halve the memory traffic of the scan and the search; the bool
    # mask is scanned as bytes (a view), not converted
    cum = valid.view(torch.uint8).cumsum(-1, dtype=torch.int32)
    count = cum[..., -1:]  # [E, N, 1]
    k = torch.arange(m, device=valid.device, dtype=torch.float32)
    step = (count.float() - 1.0) / max(m - 1, 1)
    ranks = torch.where(count > m, torch.round(k * step), k.expand(E, N, m))
    mask = k.expand(E, N, m) < count
    slots = torch.searchsorted(cum, ranks.to(torch.int32) + 1).long().clamp_max(S - 1)
    return slots, mask


def _random_subset(score: torch.Tensor, valid: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to ``m`` valid slots of ``valid`` [E, N, S], the ``m`` highest (distinct) scores, highest first."""
    E, N, S = valid.shape
    if m == 0:
        return valid.new_zeros(E, N, 0, dtype=torch.long), valid.new_zeros(E, N, 0)
    kk = min(m, S)
    top, slots = torch.topk(torch.where(valid, score, torch.full_like(score, -1)), kk, dim=-1)
    mask = top >= 0
    if kk < m:
        slots = torch.cat([slots, slots.new_zeros(E, N, m - kk)], -1)
        mask = torch.cat([mask, mask.new_zeros(E, N, m - kk)], -1)
    return slots, mask


def _pick(
    ids: torch.Tensor,
    sensed: torch.Tensor,
    free: torch.Tensor,
    in_region: torch.Tensor,
    layout: str,
    m: int,
    keys: torch.Tensor | None,
) -> tuple[torch.Tensor, ...]:
    """The listed cells of both layouts from candidate slots ``ids`` [E, N, S] (ascending cell ids)."""

    def as_ids(slots, mask):
        return torch.where(mask, torch.gather(ids, 2, slots), torch.full_like(slots, -1)), mask

    if layout == "official":  # outside the shape the authors' observation lists occupied cells too
        obs = as_ids(*_evenly_spaced(free | (sensed & ~in_region.unsqueeze(-1)), m))
        return (*obs, *as_ids(*_evenly_spaced(free, m)))
    E, N, _ = ids.shape
    score = torch.gather(keys.unsqueeze(1).expand(E, N, -1), 2, ids.clamp_min(0))
    listed = as_ids(*_random_subset(score, free, m))
    return (*listed, *listed)


# ---------------------------------------------------------------------------------------------- dense
def sense_dense(
    pos: torch.Tensor,
    cells: torch.Tensor,
    cell_valid: torch.Tensor,
    l_cell: torch.Tensor,
    rule: SensingRule,
    keys: torch.Tensor | None = None,
) -> CellSensing:
    """Every robot against every cell: ``pos`` [E, N, 2], ``cells`` [E, C, 2], ``cell_valid`` [E, C],
    ``l_cell`` [E]; ``keys`` (:func:`random_keys`) for the paper layout."""
    r_avoid, r_sense = rule.r_avoid, rule.r_sense
    E, N, _ = pos.shape
    C = cells.shape[1]
    d = distance(pos[..., 0:1], pos[..., 1:2], cells[:, None, :, 0], cells[:, None, :, 1])  # [E, N, C]
    d = d.masked_fill(~cell_valid[:, None, :], math.inf)
    near_d, target_id = d.min(-1)
    in_region = near_d < (math.sqrt(2.0) / 2.0) * l_cell[:, None]
    occupied = (d < r_avoid).any(1)
    sensed = d < r_sense
    free = sensed & ~occupied[:, None, :]
    ids = torch.where(cell_valid, torch.arange(C, device=pos.device), -1).unsqueeze(1).expand(E, N, C)  # a view
    picks = _pick(ids, sensed, free, in_region, rule.layout, rule.n_hc, keys)
    return CellSensing(target_id, in_region, occupied, *picks, ids, Computed(d))


# ---------------------------------------------------------------------------------------------- grid
def _window(radius_cells: float) -> list[tuple[int, int]]:
    """Lattice offsets (row, col), in raster order, of every cell that can lie within ``radius_cells``
    of a point within half a cell (plus slack) of the window's centre."""
    h = int(math.floor(radius_cells + 0.5 + _SLACK))
    near = lambda k: max(abs(k) - 0.5 - _SLACK, 0.0)
    return [(i, j) for i in range(-h, h + 1) for j in range(-h, h + 1) if near(i) ** 2 + near(j) ** 2 < radius_cells**2]


class CellLattice:
    """The task's shapes as lattices: cell lookup tables, boundary cells, window offsets (built once).

    A shape's cells are lattice points ``(row, col)`` with local position ``((col + u0) l, -(row + v0) l)``;
    the tables are padded by ``pad`` rows and columns on every side, so that a window around a robot
    clamped next to the shape stays inside them.
    """

    def __init__(self, regions: list[Region], r_sense: float, r_avoid: float, device: torch.device) -> None:
        l_min = min(r.l_cell for r in regions)
        reach = max(r_sense, r_avoid) / l_min
        self.h = int(math.floor(reach + 0.5 + _SLACK))
        self.pad = 2 * self.h + 1
        lattice = [self._lattice(r) for r in regions]
        self.height = max(rc[:, 0].max() for rc, _ in lattice) + 1 + 2 * self.pad
        self.width = max(rc[:, 1].max() for rc, _ in lattice) + 1 + 2 * self.pad
        G, S, C = self.height * self.width, len(regions), max(r.n_cell for r in regions)
        lut = np.full((S, G), -1, dtype=np.int64)
        cell_flat = np.zeros((S, C), dtype=np.int64)
        local = np.zeros((S, G, 2), dtype=np.float32)
        rows, cols = np.divmod(np.arange(G), self.width)
        boundary = []
        for s, (region, (rc, origin)) in enumerate(zip(regions, lattice)):
            flat = (rc[:, 0] + self.pad) * self.width + rc[:, 1] + self.pad
            lut[s, flat] = np.arange(region.n_cell)
            cell_flat[s, : region.n_cell] = flat
            # lattice points off the shape get their lattice position; cells keep their own float32 numbers,
            # so that the world positions computed from this table equal the task's cells bit for bit
            local[s, :, 0] = (cols - self.pad + origin[0]) * region.l_cell
            local[s, :, 1] = -(rows - self.pad + origin[1]) * region.l_cell
            local[s, flat] = region.cells.astype(np.float32)
            boundary.append(self._boundary(lut[s], flat, r_sense / region.l_cell))
        b_max = max(len(b) for b in boundary)
        bids = np.full((S, b_max), -1, dtype=np.int64)
        for s, b in enumerate(boundary):
            bids[s, : len(b)] = b
        as_t = lambda a, **kw: torch.as_tensor(a, device=device, **kw)
        self.lut = as_t(lut)
        self.cell_flat = as_t(cell_flat)
        self.local = as_t(local)
        self.boundary_ids = as_t(bids)
        self.origin = as_t(np.array([o for _, o in lattice], dtype=np.float32))  # [S, 2] (u0, v0)
        self.size = as_t(np.array([rc.max(0) + 1 for rc, _ in lattice], dtype=np.int64))  # [S, 2] rows, cols
        sense = _window(r_sense / l_min)
        self.offsets = as_t([i * self.width + j for i, j in sense])
        occupy = set(_window(r_avoid / l_min))
        self.occupy_slots = as_t([k for k, ij in enumerate(sense) if ij in occupy])
        if len(self.occupy_slots) != len(occupy):
            raise ValueError("grid sensing needs r_avoid <= r_sense")  # the task uses dense sensing then

    @staticmethod
    def _lattice(region: Region) -> tuple[np.ndarray, tuple[float, float]]:
        """``[n, 2]`` integer (row, col) of every cell and the lattice origin (u0, v0), checked."""
        u = region.cells[:, 0] / region.l_cell
        v = -region.cells[:, 1] / region.l_cell
        origin = (float(u.min()), float(v.min()))
        rc = np.stack([np.rint(v - origin[1]), np.rint(u - origin[0])], 1)
        on_lattice = np.abs(rc - np.stack([v - origin[1], u - origin[0]], 1)).max() < 1e-3
        key = rc[:, 0] * (rc[:, 1].max() + 1) + rc[:, 1]
        if not on_lattice or np.any(np.diff(key) <= 0):
            raise ShapeError(
                f"shape {region.name!r}: its cells are not a square lattice numbered row by row; "
                "grid sensing needs shapes built by lamarl.shapes (use sensing='dense' otherwise)"
            )
        return rc.astype(np.int64), origin

    def _boundary(self, lut: np.ndarray, flat: np.ndarray, r_sense_cells: float) -> np.ndarray:
        """Cells with a missing 8-neighbour, ascending: where the nearest cell of a distant point lies.
        (All cells when r_sense is under a cell: then 'distant' may be too close for that argument.)"""
        if r_sense_cells < 1.0:
            return np.sort(lut[flat])
        w = self.width
        around = [lut[flat + di * w + dj] for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
        return np.sort(lut[flat][np.min(around, axis=0) < 0])

    def world(self, shape_index: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, offset: torch.Tensor):
        """``[n, G, 2]`` world positions of every lattice point of the shapes placed at these poses."""
        return to_world(self.local[shape_index], cos, sin, offset)


def to_world(local: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Rotate ``local`` [n, P, 2] by (cos, sin) [n] and shift by ``offset`` [n, 2]: one formula for the
    task's cells and the lattice tables."""
    x, y = local[..., 0], local[..., 1]
    world = torch.stack([cos[:, None] * x - sin[:, None] * y, sin[:, None] * x + cos[:, None] * y], -1)
    return world + offset[:, None, :]


def window_centres(
    lattice: CellLattice,
    pos: torch.Tensor,
    l_cell: torch.Tensor,
    shape_index: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    offset: torch.Tensor,
) -> torch.Tensor:
    """``[E, N]`` flat lattice index of each robot's window centre: its lattice position, rounded, clamped
    so that the window stays inside the padded tables (however far, or NaN, the robot is)."""
    dx, dy = pos[..., 0] - offset[:, None, 0], pos[..., 1] - offset[:, None, 1]
    u = (cos[:, None] * dx + sin[:, None] * dy) / l_cell[:, None]
    v = (sin[:, None] * dx - cos[:, None] * dy) / l_cell[:, None]
    origin, size = lattice.origin[shape_index], lattice.size[shape_index]
    h = lattice.h
    row = torch.round(v - origin[:, None, 1]).long().clamp(min=-h - 1).minimum(size[:, None, 0] + h)
    col = torch.round(u - origin[:, None, 0]).long().clamp(min=-h - 1).minimum(size[:, None, 1] + h)
    return (row + lattice.pad) * lattice.width + col + lattice.pad


def sense_grid(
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
    """:func:`sense_dense`'s result from a window of lattice slots per robot. ``grid_world`` [E, G, 2] is
    :meth:`CellLattice.world` for the envs' current shapes and poses (the task keeps it with its cells)."""
    r_avoid, r_sense = rule.r_avoid, rule.r_sense
    E, N, _ = pos.shape
    G = grid_world.shape[1]
    centre = window_centres(lattice, pos, l_cell, shape_index, cos, sin, offset)  # [E, N]
    flat = (centre.unsqueeze(-1) + lattice.offsets).view(E, -1)  # [E, N*S]
    S = lattice.offsets.numel()
    ids = lattice.lut.view(-1)[flat + (shape_index * G).unsqueeze(-1)].view(E, N, S)
    valid = ids >= 0
    # one gather of (x, y) pairs: each float32 pair read as one 64-bit word
    xy = torch.gather(grid_world.view(torch.int64).squeeze(-1), 1, flat).view(torch.float32).view(E, N, S, 2)
    d = distance(pos[..., 0:1], pos[..., 1:2], xy[..., 0], xy[..., 1]).masked_fill_(~valid, math.inf)

    # occupancy: each robot marks the cells within r_avoid of it (the occupancy slots of its window)
    inner = lattice.occupy_slots
    hit = d.index_select(2, inner) < r_avoid
    marks = torch.where(hit.view(E, -1), flat.view(E, N, S).index_select(2, inner).view(E, -1), G)
    occ_grid = torch.zeros(E, G + 1, dtype=torch.bool, device=pos.device).scatter_(1, marks, True)
    cell_flat = lattice.cell_flat[shape_index]  # [E, C]
    occupied = torch.gather(occ_grid, 1, cell_flat) & cell_valid
    sensed = d < r_sense
    free = sensed & ~torch.gather(occ_grid, 1, flat).view(E, N, S)

    # nearest cell: in the window when the robot senses one; else among the boundary cells
    near_d, near_slot = d.min(-1)
    target_id = torch.gather(ids, 2, near_slot.unsqueeze(-1)).squeeze(-1)
    far = near_d >= r_sense
    if bool(far.any()):
        fe, fn = far.nonzero(as_tuple=True)
        bids = lattice.boundary_ids[shape_index[fe]]  # [F, B]
        bxy = cells.view(-1, 2)[fe.unsqueeze(-1) * cells.shape[1] + bids.clamp_min(0)]  # [F, B, 2]
        p = pos[fe, fn]
        db = distance(p[:, 0:1], p[:, 1:2], bxy[..., 0], bxy[..., 1]).masked_fill_(bids < 0, math.inf)
        bd, bslot = db.min(-1)
        near_d = near_d.index_put((fe, fn), bd)
        target_id = target_id.index_put((fe, fn), torch.gather(bids, 1, bslot.unsqueeze(-1)).squeeze(-1))
    in_region = near_d < (math.sqrt(2.0) / 2.0) * l_cell[:, None]
    picks = _pick(ids, sensed, free, in_region, rule.layout, rule.n_hc, keys)
    return CellSensing(target_id, in_region, occupied, *picks, ids, Computed(d))
