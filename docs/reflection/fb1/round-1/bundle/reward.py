def _norm(vec, eps=1e-9):
    """Euclidean norm over the last axis, kept as a trailing axis, never below eps."""
    return np.maximum(np.linalg.norm(vec, axis=-1, keepdims=True), eps)

def _limit(vec, max_norm=1.0):
    """Scale vectors [..., 2] down so that their norm is at most max_norm."""
    n = _norm(vec)
    return vec * np.minimum(1.0, max_norm / n)

def _box(vec):
    """Scale [..., 2] so that every component lies in [-1, 1] while keeping the direction."""
    m = np.maximum(np.abs(vec).max(axis=-1, keepdims=True), 1.0)
    return np.clip(vec / m, -1.0, 1.0)

def _cell_side():
    """l_cell as a scalar, or as [E, 1] in batched mode (broadcasts against [E, N])."""
    l = np.asarray(l_cell, dtype=float)
    if l.ndim == 0:
        return float(l)
    return l.reshape(-1, 1)

def _unoccupied_stats(p):
    """Centroid [E, N, 2] of the real sensed unoccupied cells, their count [E, N] and
    the mean distance [E, N] from the robot to them (0 where none)."""
    cells, cmask = get_unoccupied_cells_position()
    cells = np.asarray(cells, dtype=float)
    cmask = np.asarray(cmask, dtype=bool)
    cnt = cmask.sum(axis=-1)
    s = (cells * cmask[..., None]).sum(axis=2)
    centroid = np.where((cnt > 0)[..., None], s / np.maximum(cnt, 1)[..., None], p)
    d = np.linalg.norm(cells - p[:, :, None, :], axis=-1)
    mean_d = np.where(cnt > 0, (d * cmask).sum(axis=-1) / np.maximum(cnt, 1), 0.0)
    return centroid, cnt, mean_d

def _neighbour_geometry(p):
    """Neighbour velocities [E, N, K, 2], mask [E, N, K], distances [E, N, K, 1] and
    unit vectors [E, N, K, 2] pointing from each neighbour to the robot."""
    nbr_p, nbr_v, nmask = get_neighbor_position_and_velocity()
    nbr_p = np.asarray(nbr_p, dtype=float)
    nbr_v = np.asarray(nbr_v, dtype=float)
    nmask = np.asarray(nmask, dtype=bool)
    diff = p[:, :, None, :] - nbr_p
    dist = _norm(diff)
    unit = diff / dist
    return nbr_v, nmask, dist, unit

def reward_conditions():
    p, _ = get_robot_position_and_velocity()
    p = np.asarray(p, dtype=float)

    # Sub-goal 1: inside the target region.
    inside = np.asarray(is_within_target_region(), dtype=bool)

    # Sub-goal 2: no collision with any sensed neighbour (small safety margin over 2 * r_avoid).
    _, nmask, dist, _ = _neighbour_geometry(p)
    collide = np.any(nmask & (dist[..., 0] < 2.2 * r_avoid), axis=-1)

    # Sub-goal 3: at the interior of the sensed unoccupied cells: their centroid is close to the
    # robot relative to how far the cells lie (scale-free); none sensed = nothing left nearby.
    centroid, c_cnt, mean_d = _unoccupied_stats(p)
    off = np.linalg.norm(centroid - p, axis=-1)
    thr = np.maximum(_cell_side(), 0.45 * mean_d)
    interior = (c_cnt == 0) | (off < thr)

    return {
        "within_target_region": inside,
        "no_collision": ~collide,
        "at_unoccupied_interior": interior,
    }

def compute_reward():
    conds = reward_conditions()
    ok = None
    for c in conds.values():
        c = np.asarray(c, dtype=bool)
        ok = c if ok is None else (ok & c)
    return ok.astype(np.float32)
