"""Shared by the safety tests: good function pairs, fast limits, snapshots, and process bookkeeping."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from lamarl.functions.api import Snapshot, snapshot_from_task
from lamarl.functions.safety import Limits
from lamarl.tasks.assembly import AssemblyTask

# The child's CPU budget is what is left after its own start-up (numpy's import alone takes ~0.5-1.5 s of CPU
# on a loaded machine), and the wall budget must outlast a slow start: with 2 s of CPU and 3 s of wall, memory
# bombs on a loaded machine were stopped by a timer before they reached the memory limit.
FAST = Limits(wall_seconds=8.0, cpu_seconds=4.0, memory_mb=512)

ROBOT_POLICY = '''
def robot_policy(robot_id: int) -> np.ndarray:
    """Attraction to the target cell plus repulsion from neighbours closer than 2 r_avoid."""
    p, v = get_robot_position_and_velocity(robot_id)
    force = 2.0 * (get_target_cell_position(robot_id) - p)
    for j in get_neighbor_id_list(robot_id):
        q, _ = get_robot_position_and_velocity(j)
        d = p - q
        dist = np.linalg.norm(d)
        if 0 < dist < 2 * r_avoid:
            force += 3.0 * (2 * r_avoid - dist) / dist * d
    return np.clip(force, -1.0, 1.0)
'''
ROBOT_REWARD = '''
def too_close(p, q):
    return np.linalg.norm(p - q) < 2 * r_avoid


def compute_reward(robot_id):
    """1 inside the target region with no neighbour closer than 2 r_avoid, else 0."""
    if not is_within_target_region(robot_id):
        return 0
    p, _ = get_robot_position_and_velocity(robot_id)
    for j in get_neighbor_id_list(robot_id):
        q, _ = get_robot_position_and_velocity(j)
        if too_close(p, q):
            return 0
    return 1
'''
BATCHED_POLICY = """
GAIN_TARGET = 2.0
GAIN_AVOID = 3.0


def robot_policy():
    p, v = get_robot_position_and_velocity()
    npos, nvel, mask = get_neighbor_position_and_velocity()
    force = GAIN_TARGET * (get_target_cell_position() - p)
    d = p[:, :, None, :] - npos
    dist = np.linalg.norm(d, axis=-1)
    close = mask & (dist < 2 * r_avoid) & (dist > 0)
    push = np.where(close, (2 * r_avoid - dist) / np.maximum(dist, 1e-9), 0.0)
    force = force + GAIN_AVOID * (push[..., None] * d).sum(axis=2)
    return np.clip(force, -1, 1)
"""
BATCHED_REWARD = """
def compute_reward():
    p, _ = get_robot_position_and_velocity()
    npos, _, mask = get_neighbor_position_and_velocity()
    dist = np.linalg.norm(p[:, :, None, :] - npos, axis=-1)
    collide = (mask & (dist < 2 * r_avoid)).any(axis=-1)
    return (is_within_target_region() & ~collide).astype(float)
"""
GOOD = {"robot": (ROBOT_POLICY, ROBOT_REWARD), "batched": (BATCHED_POLICY, BATCHED_REWARD)}


def make_snapshots() -> list[Snapshot]:
    """Two states: 2 envs at reset, then 1 env after a step (each module's ``snapshots`` fixture)."""
    task = AssemblyTask(n_envs=2)
    task.reset(seed=0)
    first = snapshot_from_task(task)
    task.step(torch.zeros(task.pos.shape))
    return [first, snapshot_from_task(task).select([1])]


def crowded_snapshot() -> Snapshot:
    """Hand-made: 1 env, 3 robots all inside the region; robots 0 and 1 collide, robot 2 is alone."""
    pos = np.array([[[0.0, 0.0], [0.1, 0.0], [1.0, 1.0]]])
    ids = np.array([[[1, -1], [0, -1], [-1, -1]]])
    mask = ids >= 0
    cells = np.zeros((1, 3, 1, 2))
    return Snapshot(
        position=pos,
        velocity=np.zeros_like(pos),
        neighbor_ids=ids,
        neighbor_mask=mask,
        target_cell=pos.copy(),
        in_region=np.ones((1, 3), bool),
        cell_pos=cells,
        cell_mask=np.zeros((1, 3, 1), bool),
        l_cell=np.array([0.05]),
        r_avoid=0.1,
        r_sense=0.4,
    )


def children_of_me() -> list[int]:
    me, found = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == me:
                found.append(int(entry.name))
    return found


def sandbox_processes() -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if f"lamarl-sandbox-of-{os.getpid()}".encode() in cmd:  # ours, even when orphaned
                found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    """Running (a killed process may linger as a zombie until its new parent reaps it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")
