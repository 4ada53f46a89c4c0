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

def _neighbours():
    nbr_p, nbr_v, nmask = get_neighbor_position_and_velocity()
    return (np.asarray(nbr_p, dtype=float), np.asarray(nbr_v, dtype=float),
            np.asarray(nmask, dtype=bool))

def _neighbour_geometry(p, nbr_p):
    diff = p[:, :, None, :] - nbr_p
    dist = _norm(diff)
    unit = diff / dist
    return dist, unit

def _unoccupied_stats(p, cells, cmask):
    """Centroid [E, N, 2], count [E, N], mean distance [E, N] of ALL sensed free cells and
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

def _voronoi_stats(p, cells, cmask, nbr_p, nmask):
    """Statistics of the robot's OWN share of the sensed free cells: the free cells closer to
    it than to any sensed neighbour (its local Voronoi region). Centroid [E, N, 2] (own
    position where the share is empty), count [E, N], mean distance [E, N].
    Moving to this centroid is Lloyd's coverage rule: it splits the free cells evenly between
    robots (low M2) and keeps edge robots on the edge instead of pulling them into the crowd."""
    d_self = np.linalg.norm(cells - p[:, :, None, :], axis=-1)              # [E, N, M]
    if nbr_p.shape[2] > 0:
        d_nb = np.linalg.norm(cells[:, :, :, None, :] - nbr_p[:, :, None, :, :], axis=-1)
        d_nb = np.where(nmask[:, :, None, :], d_nb, np.inf)                 # [E, N, M, K]
        d_min = d_nb.min(axis=-1)
    else:
        d_min = np.full(d_self.shape, np.inf)
    mine = cmask & (d_self <= d_min)
    cnt = mine.sum(axis=-1)
    has = cnt > 0
    s = (cells * mine[..., None]).sum(axis=2)
    centroid = np.where(has[..., None], s / np.maximum(cnt, 1)[..., None], p)
    mean_d = np.where(has, (d_self * mine).sum(axis=-1) / np.maximum(cnt, 1), 0.0)
    return centroid, cnt, mean_d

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
    nbr_p, nbr_v, nmask = _neighbours()
    v_cent, v_cnt, _ = _voronoi_stats(p, cells, cmask, nbr_p, nmask)
    has_vor = (v_cnt > 0)[..., None]

    # 1) Entering (kept): head for the nearest cell, biased towards the nearest FREE cell so
    #    that arriving robots spread along the boundary instead of piling up at one entry point.
    to_t = np.asarray(get_target_cell_position(), dtype=float) - p
    d_t = _norm(to_t)
    f_t = to_t / d_t * np.clip(d_t / lc, 0.0, 1.0)
    to_f = nearest - p
    f_f = to_f / _norm(to_f) * has_free
    f_enter = _limit(f_t + 0.7 * f_f, 1.0) * outside

    # 2) Collision avoidance (kept, slightly longer reach: 2.5 r_avoid). The trained swarm broke
    #    the 2 r_avoid spacing in 45 % of robot-steps, so overlapping disks wasted coverage.
    dist, unit = _neighbour_geometry(p, nbr_p)
    m = nmask[..., None].astype(float)
    d_safe = 2.0 * ra
    d_rep = 2.5 * ra
    x = np.clip((d_rep - dist) / (d_rep - d_safe), 0.0, 3.0)
    w_pos = x + x ** 2
    rel_v = v[:, :, None, :] - nbr_v
    closing = np.clip(-(rel_v * unit).sum(axis=-1, keepdims=True), 0.0, None)
    gap = np.maximum(dist - d_safe, 0.05 * ra)
    ttc = gap / np.maximum(closing, 1e-6)
    w_vel = np.clip(1.0 - ttc / 0.5, 0.0, 1.0) * (dist < 3.0 * ra)
    f_avoid = _limit(((w_pos + w_vel) * unit * m).sum(axis=2), 2.0)

    # 3) Synchronisation with neighbours, and damping inside to stop oscillation.
    n_cnt = nmask.sum(axis=-1)
    mean_v = (nbr_v * m).sum(axis=2) / np.maximum(n_cnt, 1)[..., None]
    f_sync = _limit(np.where((n_cnt > 0)[..., None], mean_v - v, 0.0), 1.0)
    f_damp = -_limit(v, 1.0) * inside[..., None]

    # 4) Exploration. Round 2 pulled every robot to the centroid of ALL sensed free cells: that
    #    centroid sits at the middle of a crowd (free cells all around it) and inside the shape
    #    for edge robots, so the swarm stayed clumped and the edge ring stayed empty
    #    (M1 0.45 vs 0.54 for Mean-shift). Now the main pull is Lloyd's rule, to the centroid
    #    of the robot's own Voronoi share of the free cells; a weak pull to the centroid of all
    #    free cells is kept inside for long-range exploration, a full one outside / without a share.
    off_v = v_cent - p
    g_v = np.maximum(1.5 * ra, 2.0 * lc)
    f_lloyd = _limit(off_v / g_v, 1.0) * has_vor
    off_g = centroid - p
    f_global = _limit(off_g / (0.2 * r_sense), 1.0) * has_free
    w_g = np.where(inside[..., None] & has_vor, 0.25, 1.0)
    f_explore = f_lloyd + w_g * f_global

    danger = np.clip(_norm(f_avoid), 0.0, 1.0)
    f_goal = (f_enter + f_explore) * (1.0 - 0.5 * danger)
    action = f_goal + 1.5 * f_avoid + 0.5 * f_sync + 0.4 * f_damp
    return _box(action)

def reward_conditions():
    p, _ = get_robot_position_and_velocity()
    p = np.asarray(p, dtype=float)

    # Sub-goal 1: inside the target region.
    inside = np.asarray(is_within_target_region(), dtype=bool)

    # Sub-goal 2: no collision: no sensed neighbour closer than 2 * r_avoid (disks do not overlap,
    # so no coverage is wasted).
    nbr_p, _, nmask = _neighbours()
    dist, _ = _neighbour_geometry(p, nbr_p)
    collide = np.any(nmask & (dist[..., 0] < 2.0 * r_avoid), axis=-1)

    # Sub-goal 3: at the centroid of its own Voronoi share of the sensed free cells (the
    # equilibrium of the Lloyd exploration: an even split of the free cells, which the old
    # all-cells centroid did not reward, since it also held in the middle of a clump).
    # Without a share, fall back to the all-cells centroid test; no free cell sensed = done.
    cells, cmask = _free_cells()
    centroid, c_cnt, mean_d, _ = _unoccupied_stats(p, cells, cmask)
    v_cent, v_cnt, mean_dv = _voronoi_stats(p, cells, cmask, nbr_p, nmask)
    lc = _cell_side()
    off_v = np.linalg.norm(v_cent - p, axis=-1)
    ok_v = off_v < np.maximum(lc, 0.5 * mean_dv)
    off = np.linalg.norm(centroid - p, axis=-1)
    ok_all = off < np.maximum(lc, 0.45 * mean_d)
    balanced = (c_cnt == 0) | np.where(v_cnt > 0, ok_v, ok_all)

    return {
        "within_target_region": inside,
        "no_collision": ~collide,
        "at_voronoi_free_centroid": balanced,
    }
