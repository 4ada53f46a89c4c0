def compute_reward():
    """The paper's sparse reward over all robots: in region AND no collision AND at the interior."""
    position, _ = get_robot_position_and_velocity()
    neighbor_position, _, neighbor_mask = get_neighbor_position_and_velocity()
    in_region = is_within_target_region()

    gap = np.linalg.norm(neighbor_position - position[:, :, np.newaxis, :], axis=-1)
    no_collision = np.logical_not(np.any(neighbor_mask & (gap < 2 * r_avoid), axis=-1))

    cells, cell_mask = get_unoccupied_cells_position()
    count = np.sum(cell_mask, axis=-1)
    centroid = np.sum(cells * cell_mask[..., np.newaxis], axis=2) / np.maximum(count, 1)[..., np.newaxis]
    at_interior = (count > 0) & (np.linalg.norm(centroid - position, axis=-1) < 0.05)

    return (in_region & no_collision & at_interior).astype(np.float64)
