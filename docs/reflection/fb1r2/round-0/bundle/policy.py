def _norm(vec, eps=1e-9):
    return np.maximum(np.linalg.norm(vec, axis=-1, keepdims=True), eps)

def _limit(vec, max_norm=1.0):
    n = _norm(vec)
    return vec * np.minimum(1.0, max_norm / n)

def _box(vec):
    m = np.maximum(np.abs(vec).max(axis=-1, keepdims=True), 1.0)
    return np.clip(vec / m, -1.0, 1.0)

def _cell_side():
    """l_cell as a scalar, or as [E, 1] in batched mode (broadcasts against [E, N])."""
    l = np.asarray(l_cell, dtype=float)
    if l.ndim == 0:
        return float(l)
    return l.reshape(-1, 1)

def _cell_side3():
    """l_cell as a scalar, or as [E, 1, 1] in batched mode (broadcasts against [E, N, 1])."""
    l = np.asarray(l_cell, dtype=float)
    if l.ndim == 0:
        return float(l)
    return l.reshape(-1, 1, 1)

def _free_cells():
    cells, cmask = get_unoccupied_cells_position()
    return np.asarray(cells, dtype=float), np.asarray(cmask, dtype=bool)

def _unoccupied_stats(p, cells, cmask):
    """Centroid [E, N, 2], count [E, N], mean distance [E, N] of the sensed free cells and
    the nearest free cell [E, N, 2] (the robot's own position where none)."""
    cnt = cmask.sum(axis=-1)
    s = (cells * cmask[..., None]).sum(axis=2)
    has = cnt > 0
    centroid = np.where(has[..., None], s / np.maximum(cnt, 1)[..., None], p)
    d = np.linalg.norm(cells - p[:, :, None, :], axis=-1)
    mean_d = np.where(has, (d * cmask).sum(axis=-1) / np.maximum(cnt, 1), 0.0)
    d_m = np.where(cmask, d, np.inf)
    idx = np.argmin(d_m, axis=-1)
    idx4 = np.repeat(idx[..., None, None], 2, axis=-1)
    nearest = np.take_along_axis(cells, idx4, axis=2)[:, :, 0, :]
    nearest = np.where(has[..., None], nearest, p)
    return centroid, cnt, mean_d, nearest

def _neighbour_geometry(p):
    nbr_p, nbr_v, nmask = get_neighbor_position_and_velocity()
    nbr_p = np.asarray(nbr_p, dtype=float)
    nbr_v = np.asarray(nbr_v, dtype=float)
    nmask = np.asarray(nmask, dtype=bool)
    diff = p[:, :, None, :] - nbr_p
    dist = _norm(diff)
    unit = diff / dist
    return nbr_v, nmask, dist, unit

def robot_policy():
    p, v = get_robot_position_and_velocity()
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    inside = np.asarray(is_within_target_region(), dtype=bool)
    outside = (~inside)[..., None]
    ra = max(float(r_avoid), 1e-9)
    lc = _cell_side3()
    cells, cmask = _free_cells()
    centroid, c_cnt, _, nearest = _unoccupied_stats(p, cells, cmask)
    has_free = (c_cnt > 0)[..., None]

    # 1) Entering: head for the nearest cell, biased towards the nearest FREE cell so that
    #    arriving robots spread along the boundary instead of piling up at one entry point.
    to_t = np.asarray(get_target_cell_position(), dtype=float) - p
    d_t = _norm(to_t)
    f_t = to_t / d_t * np.clip(d_t / lc, 0.0, 1.0)
    to_f = nearest - p
    f_f = to_f / _norm(to_f) * has_free
    f_enter = _limit(f_t + 0.7 * f_f, 1.0) * outside

    # 2) Collision avoidance: short range (starts at 2.4 r_avoid) so the swarm can pack densely,
    #    steep near and inside contact, plus a time-to-contact term for closing neighbours.
    nbr_v, nmask, dist, unit = _neighbour_geometry(p)
    m = nmask[..., None].astype(float)
    d_safe = 2.0 * ra
    d_rep = 2.4 * ra
    x = np.clip((d_rep - dist) / (d_rep - d_safe), 0.0, 3.0)
    w_pos = x + x ** 2
    rel_v = v[:, :, None, :] - nbr_v
    closing = np.clip(-(rel_v * unit).sum(axis=-1, keepdims=True), 0.0, None)
    gap = np.maximum(dist - d_safe, 0.05 * ra)
    ttc = gap / np.maximum(closing, 1e-6)
    w_vel = np.clip(1.0 - ttc / 0.5, 0.0, 1.0) * (dist < 3.0 * ra)
    f_avoid = _limit(((w_pos + w_vel) * unit * m).sum(axis=2), 2.0)

    # 3) Synchronisation with neighbours, and light damping inside to stop oscillation.
    n_cnt = nmask.sum(axis=-1)
    mean_v = (nbr_v * m).sum(axis=2) / np.maximum(n_cnt, 1)[..., None]
    f_sync = _limit(np.where((n_cnt > 0)[..., None], mean_v - v, 0.0), 1.0)
    f_damp = -_limit(v, 1.0) * inside[..., None]

    # 4) Exploration: proportional pull to the centroid of sensed free cells (vanishes at the
    #    centroid, which is exactly the reward's interior condition).
    offset = centroid - p
    f_explore = _limit(offset / (0.2 * r_sense), 1.0) * has_free

    danger = np.clip(_norm(f_avoid), 0.0, 1.0)
    f_goal = (f_enter + f_explore) * (1.0 - 0.5 * danger)
    action = f_goal + 1.5 * f_avoid + 0.5 * f_sync + 0.3 * f_damp
    return _box(action)

def reward_conditions():
    p, _ = get_robot_position_and_velocity()
    p = np.asarray(p, dtype=float)

    # Sub-goal 1: inside the target region.
    inside = np.asarray(is_within_target_region(), dtype=bool)

    # Sub-goal 2: no collision: no sensed neighbour closer than 2 * r_avoid (the true collision
    # distance; the former 2.2 margin penalised the dense packing that coverage requires).
    _, nmask, dist, _ = _neighbour_geometry(p)
    collide = np.any(nmask & (dist[..., 0] < 2.0 * r_avoid), axis=-1)

    # Sub-goal 3: at the interior of the sensed unoccupied cells (centroid offset small relative
    # to their mean distance); none sensed = nothing left nearby.
    cells, cmask = _free_cells()
    centroid, c_cnt, mean_d, _ = _unoccupied_stats(p, cells, cmask)
    off = np.linalg.norm(centroid - p, axis=-1)
    thr = np.maximum(_cell_side(), 0.45 * mean_d)
    interior = (c_cnt == 0) | (off < thr)

    return {
        "within_target_region": inside,
        "no_collision": ~collide,
        "at_unoccupied_interior": interior,
    }
