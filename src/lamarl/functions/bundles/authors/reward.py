def compute_reward():
    """The MDR baseline's manually designed reward (paper, "Comparison Experiments"), batched.

    1 when the robot is within the shape, collides with no neighbour, and the cosine-weighted mean of
    its sensed unoccupied cells is within delta = 0.05 m of it (rho_k = 0.5 (1 + cos(pi d_k / r_sense))).
    """
    position, _ = get_robot_position_and_velocity()
    neighbor_position, _, neighbor_mask = get_neighbor_position_and_velocity()
    in_region = is_within_target_region()

    gap = np.linalg.norm(neighbor_position - position[:, :, np.newaxis, :], axis=-1)
    no_collision = np.logical_not(np.any(neighbor_mask & (gap < 2 * r_avoid), axis=-1))

    cells, cell_mask = get_unoccupied_cells_position()
    offset = cells - position[:, :, np.newaxis, :]
    distance = np.linalg.norm(offset, axis=-1)
    weight = np.where(cell_mask & (distance <= r_sense), 0.5 * (1.0 + np.cos(np.pi * distance / r_sense)), 0.0)
    total = np.sum(weight, axis=-1)
    shift = np.sum(weight[..., np.newaxis] * offset, axis=2) / np.maximum(total, 1e-12)[..., np.newaxis]
    explored = (total > 0) & (np.linalg.norm(shift, axis=-1) <= 0.05)

    return (in_region & no_collision & explored).astype(np.float64)
