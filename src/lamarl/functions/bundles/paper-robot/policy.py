def robot_policy(robot_id):
    """Prior policy of the paper (its Fig. 4c): one force per basic skill, summed and clipped.

    Skills: movement towards the target region (attraction), collision avoidance (repulsion from
    neighbours closer than the collision distance 2 * r_avoid), synchronisation with the neighbours'
    mean velocity (fewer oscillations). Gains as in the authors' environment (2, 3, 2).
    """
    position, velocity = get_robot_position_and_velocity(robot_id)

    attraction = np.zeros(2)
    if not is_within_target_region(robot_id):
        offset = get_target_cell_position(robot_id) - position
        distance = np.linalg.norm(offset)
        if distance > 0:
            attraction = 2.0 * offset / distance

    repulsion = np.zeros(2)
    neighbor_velocities = []
    for neighbor_id in get_neighbor_id_list(robot_id):
        neighbor_position, neighbor_velocity = get_robot_position_and_velocity(neighbor_id)
        neighbor_velocities.append(neighbor_velocity)
        away = position - neighbor_position
        distance = np.linalg.norm(away)
        if 0 < distance < 2 * r_avoid:
            repulsion = repulsion + 3.0 * (2 * r_avoid / distance - 1.0) * away / distance

    synchronization = np.zeros(2)
    if len(neighbor_velocities) > 0:
        synchronization = 2.0 * (np.mean(np.array(neighbor_velocities), axis=0) - velocity)

    return np.clip(attraction + repulsion + synchronization, -1.0, 1.0)
