def compute_reward(robot_id):
    """Sparse reward of the paper (its Fig. 4d): 1 when every key sub-goal holds, else 0.

    Sub-goals: the robot is within the target region; it collides with no neighbour (no neighbour
    closer than 2 * r_avoid); it sits at the interior of the unoccupied cells it senses (their centroid
    is within 0.05 m of it, the authors' threshold).
    """
    position, _ = get_robot_position_and_velocity(robot_id)

    in_region = is_within_target_region(robot_id)

    no_collision = True
    for neighbor_id in get_neighbor_id_list(robot_id):
        neighbor_position, _ = get_robot_position_and_velocity(neighbor_id)
        if np.linalg.norm(neighbor_position - position) < 2 * r_avoid:
            no_collision = False

    cells = get_unoccupied_cells_position(robot_id)
    at_interior = False
    if len(cells) > 0:
        at_interior = np.linalg.norm(np.mean(cells, axis=0) - position) < 0.05

    if in_region and no_collision and at_interior:
        return 1
    return 0
