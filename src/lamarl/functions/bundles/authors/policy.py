def robot_policy():
    """The paper's prior policy over all robots at once: attraction + repulsion + synchronisation."""
    position, velocity = get_robot_position_and_velocity()
    neighbor_position, neighbor_velocity, neighbor_mask = get_neighbor_position_and_velocity()

    offset = get_target_cell_position() - position
    distance = np.linalg.norm(offset, axis=-1, keepdims=True)
    outside = np.logical_not(is_within_target_region())[..., np.newaxis]
    attraction = np.where(outside & (distance > 0), 2.0 * offset / np.maximum(distance, 1e-12), 0.0)

    away = position[:, :, np.newaxis, :] - neighbor_position
    gap = np.linalg.norm(away, axis=-1)
    close = neighbor_mask & (gap > 0) & (gap < 2 * r_avoid)
    safe_gap = np.where(close, gap, 1.0)
    strength = np.where(close, 3.0 * (2 * r_avoid / safe_gap - 1.0), 0.0)
    repulsion = np.sum(strength[..., np.newaxis] * away / safe_gap[..., np.newaxis], axis=2)

    count = np.sum(neighbor_mask, axis=-1, keepdims=True)
    mean_velocity = np.sum(neighbor_velocity * neighbor_mask[..., np.newaxis], axis=2) / np.maximum(count, 1)
    synchronization = np.where(count > 0, 2.0 * (mean_velocity - velocity), 0.0)

    return np.clip(attraction + repulsion + synchronization, -1.0, 1.0)
