"""Robot-robot neighbour lists from a cell list, so that a large swarm never forms ``[E, N, N]`` tensors.

Every robot-robot term (contacts, the nearest neighbours of the observation, collisions, Mean-shift's
avoidance and consensus) looks only at robots within a radius. At N = 1000 the pair matrix is a million
entries per env, which is most of a step. A cell list finds the same neighbours at a cost linear in N.
Robots are bucketed into square cells of side >= the radius. Each robot tests the robots of its 3 x 3
block of cells.

The list is exact: it holds every robot within the radius, whatever the density. Its width K is the
largest neighbour count of the step. Distances use the explicit formula ``sqrt(dx^2 + dy^2)``, as the pair
matrix of small swarms does (:func:`pair_distances`), the root correctly rounded (:mod:`lamarl.sim.distance`):
both give the same number for the same pair.
"""

from __future__ import annotations

import torch

from lamarl.jit import kernel
from lamarl.sim.distance import root

# below this many robots the pair matrix is cheaper; the list makes Mean-shift's closed loop in one env
# 1.3x faster at 300 robots and 2.5x at 1000 (docs/benchmarks.md)
LIST_MIN_ROBOTS = 300


def use_list(n_robots: int, mode: str = "auto") -> bool:
    """Whether robot pairs come from a neighbour list (``"list"``), the pair matrix (``"dense"``) or by size."""
    if mode not in ("auto", "dense", "list"):
        raise ValueError(f"pairs must be auto, dense or list, got {mode!r}")
    return mode == "list" or (mode == "auto" and n_robots >= LIST_MIN_ROBOTS)


def pair_distances(pos: torch.Tensor) -> torch.Tensor:
    """The pair matrix ``[E, N, N]`` of robot-robot distances (m), inf on the diagonal.

    The explicit formula, so that a pair has the distance :func:`within_radius` gives it (``torch.cdist``
    takes ``|a|^2 + |b|^2 - 2ab`` from N = 25 on, off by ~1e-6 m), its root correctly rounded
    (:mod:`lamarl.sim.distance`). On the CPU a compiled loop writes them, 4x faster at 1024 envs of 30 robots.
    """
    E, N, _ = pos.shape
    compiled = kernel("lamarl.sim.neighbours_kernel", "pair_matrix") if pos.device.type == "cpu" else None
    if compiled is not None and pos.dtype == torch.float32 and not pos.requires_grad:
        out = torch.empty(E, N, N, dtype=torch.float32)
        compiled(pos.detach().contiguous().numpy(), out.numpy())
        return out
    x, y = pos[..., 0], pos[..., 1]
    dx, dy = x.unsqueeze(2) - x.unsqueeze(1), y.unsqueeze(2) - y.unsqueeze(1)
    eye = torch.eye(N, dtype=torch.bool, device=pos.device)
    # the diagonal's root taken of 1, not 0: a gradient through sqrt(0) would be NaN
    return root((dx * dx + dy * dy).masked_fill(eye, 1.0)).masked_fill(eye, float("inf"))


def neighbours_in_pair_matrix(
    pair: torch.Tensor, n_slots: int, r_sense: float, contact: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """What perception reads off the pair matrix ``pair`` ``[E, N, N]``: each robot's neighbours within
    ``r_sense``, nearest first, ties by robot id (as :func:`within_radius` orders them), at most
    ``min(n_slots, N - 1)`` of them, as ids ``[E, N, n_slots]`` (-1 padded) and a mask; whether each robot is
    closer than ``contact`` to another (``[E, N]``); and each env's count of such pairs (``[E]``).

    The neighbours are a stable ascending sort's first entries, masked where they reach ``r_sense``. On the
    CPU one compiled pass per row gives all four, ranking only the robots within ``r_sense``."""
    E, N, P = pair.shape
    if P != N:
        raise ValueError(f"the pair matrix must be [E, N, N], got {tuple(pair.shape)}")
    compiled = (
        kernel("lamarl.sim.neighbours_kernel", "neighbours_in_pair_matrix") if pair.device.type == "cpu" else None
    )
    if compiled is not None and pair.dtype == torch.float32 and not pair.requires_grad:
        ids = torch.empty(E, N, n_slots, dtype=torch.long)
        mask = torch.empty(E, N, n_slots, dtype=torch.bool)
        collide, n_pairs = torch.empty(E, N, dtype=torch.bool), torch.empty(E, dtype=torch.long)
        compiled(pair.detach().contiguous().numpy(), r_sense, contact, ids.numpy(), mask.numpy(), collide.numpy(),
                 n_pairs.numpy())  # fmt: skip
        return ids, mask, collide, n_pairs
    return neighbours_in_pair_matrix_torch(pair, n_slots, r_sense, contact)


def neighbours_in_pair_matrix_torch(
    pair: torch.Tensor, n_slots: int, r_sense: float, contact: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`neighbours_in_pair_matrix` in tensor operations (any device)."""
    near_d, near_id = torch.sort(pair, dim=-1, stable=True)
    ids, mask = _within(near_d, near_id, min(n_slots, pair.shape[1] - 1), n_slots, r_sense)
    close = pair < contact
    return ids, mask, close.any(-1), torch.triu(close, diagonal=1).sum((1, 2))


def neighbours_in_list(
    ids: torch.Tensor, dist: torch.Tensor, n_slots: int, r_sense: float, contact: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`neighbours_in_pair_matrix`'s four results from a neighbour list (:func:`within_radius`'s ``ids`` and
    ``dist`` ``[E, N, K]``, nearest first, which must reach ``r_sense`` and ``contact``)."""
    near, mask = _within(dist, ids, min(n_slots, dist.shape[1] - 1, dist.shape[2]), n_slots, r_sense)
    close = dist < contact
    return near, mask, close.any(-1), close.sum((1, 2)) // 2  # each pair is listed by both robots


def _within(dist: torch.Tensor, ids: torch.Tensor, k: int, n_slots: int, r_sense: float):
    """The first ``k`` of rows sorted nearest first, masked where they reach ``r_sense``, padded to ``n_slots``
    with id -1."""
    E, N, _ = dist.shape
    mask = dist[..., :k] < r_sense
    pad = n_slots - k
    near = torch.cat([torch.where(mask, ids[..., :k], -1), ids.new_full((E, N, pad), -1)], -1)
    return near, torch.cat([mask, mask.new_zeros(E, N, pad)], -1)


def within_radius(pos: torch.Tensor, radius: float, extent: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Every other robot within ``radius`` (m, inclusive) of each robot, nearest first.

    ``pos`` ``[E, N, 2]``; robots are expected inside ``[-extent, extent]^2``. A robot outside it still
    gets correct neighbours: the outermost cells take it. Returns ``ids`` ``[E, N, K]`` (long, -1
    padded) and ``dist`` ``[E, N, K]`` (m, inf padded), with K >= 1. On the CPU the compiled loops of
    :mod:`lamarl.sim.neighbours_kernel` find them (4-20x faster), elsewhere torch.
    """
    if not extent > 0:
        raise ValueError(f"extent must be > 0, got {extent}")
    compiled = kernel("lamarl.sim.neighbours_kernel", "within_radius_kernel") if pos.device.type == "cpu" else None
    if compiled is not None and pos.dtype == torch.float32:
        return compiled(pos, radius, extent)
    return within_radius_torch(pos, radius, extent)


def within_radius_torch(pos: torch.Tensor, radius: float, extent: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`within_radius` in tensor operations (any device)."""
    E, N, _ = pos.shape
    dev = pos.device
    # cells per axis, each a little wider than the radius: float32 rounding of a cell index can then never
    # put two robots within the radius two cells apart
    G = max(1, int(2.0 * extent / (1.001 * radius + 1e-6)))
    side = 2.0 * extent / G
    cell = ((pos + extent) / side).floor().long().clamp_(0, G - 1)  # [E, N, 2]
    env = torch.arange(E, device=dev).view(E, 1)
    flat = (env * G + cell[..., 0]) * G + cell[..., 1]  # [E, N] cell id over all envs
    order = torch.argsort(flat.reshape(-1))  # robots grouped by cell
    sorted_cells = flat.reshape(-1)[order]
    M = int(torch.unique_consecutive(sorted_cells, return_counts=True)[1].max())  # the fullest cell
    # memory in N, not in the number of cells: each block cell's robots are found by binary search
    step = torch.tensor([-1, 0, 1], device=dev)
    block = torch.stack(torch.meshgrid(step, step, indexing="ij"), -1).reshape(9, 2)
    nb = cell.unsqueeze(2) + block  # [E, N, 9, 2] the 3 x 3 block
    inside = ((nb >= 0) & (nb < G)).all(-1)
    nb = nb.clamp(0, G - 1)
    nb_flat = (env.unsqueeze(-1) * G + nb[..., 0]) * G + nb[..., 1]  # [E, N, 9]
    start = torch.searchsorted(sorted_cells, nb_flat.reshape(-1)).view(E, N, 9)
    n_in = (torch.searchsorted(sorted_cells, nb_flat.reshape(-1), right=True).view(E, N, 9) - start) * inside
    rank = torch.arange(M, device=dev)
    slot = (start.unsqueeze(-1) + rank).reshape(E, N, 9 * M)
    ok = (rank < n_in.unsqueeze(-1)).reshape(E, N, 9 * M)
    cand = order[slot.clamp_max(E * N - 1)] - (env * N).unsqueeze(-1)  # [E, N, 9M] robot ids in the env
    cand = torch.where(ok, cand, torch.zeros_like(cand))
    other = torch.gather(pos, 1, cand.reshape(E, -1, 1).expand(-1, -1, 2)).reshape(E, N, 9 * M, 2)
    delta = other - pos.unsqueeze(2)
    dist = root(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1])
    self_id = torch.arange(N, device=dev).view(1, N, 1)
    ok &= (cand != self_id) & (dist <= radius) & torch.isfinite(dist)
    K = max(1, int(ok.sum(-1).max()))
    dist = torch.where(ok, dist, torch.full_like(dist, float("inf")))
    # nearest first, ties by robot id, the padding last: a stable sort by distance of the candidates in id
    # order (top-k has no tie rule, and coincident robots or a lattice of them tie)
    by_id = torch.argsort(torch.where(ok, cand, torch.full_like(cand, N)), dim=-1, stable=True)
    dist, cand = torch.gather(dist, -1, by_id), torch.gather(cand, -1, by_id)
    dist, pick = torch.sort(dist, dim=-1, stable=True)
    dist, pick = dist[..., :K], pick[..., :K]
    ids = torch.where(torch.isfinite(dist), torch.gather(cand, -1, pick), torch.full_like(pick, -1))
    return ids, dist


def pair_values(values: torch.Tensor, ids: torch.Tensor | None) -> torch.Tensor:
    """``values`` ``[E, N, D]`` of each robot's pair partners: ``[E, N, P, D]``.

    ``ids`` None means the pair matrix: partner j of every robot is robot j (P = N, a view, no copy).
    Otherwise ``ids`` ``[E, N, K]`` from :func:`within_radius`; padded slots hold robot 0's values
    (their distance is inf, which every term masks).
    """
    E, N, D = values.shape
    if ids is None:
        return values.unsqueeze(1).expand(E, N, N, D)
    K = ids.shape[-1]
    rows = ids.clamp_min(0).reshape(E, N * K, 1).expand(-1, -1, D)
    return torch.gather(values, 1, rows).reshape(E, N, K, D)
