"""MADDPG with the LAMARL prior-policy regulariser: networks, replay buffer, update, training runs."""
