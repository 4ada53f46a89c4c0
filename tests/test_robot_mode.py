"""Robot-mode functions: the per-env API tables and the per-robot loop give what reading the snapshot afresh on
every call gave, bit for bit, for the bundled robot-mode bundles and for code that changes what it is given."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lamarl.functions.api import RobotAPI, Snapshot, api_namespace, snapshot_from_task
from lamarl.functions.bundle import load_bundle, sample_snapshots
from lamarl.functions.safety import compile_functions
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

ROBOT_BUNDLES = ("paper-robot", "frontier-robot-1")


class ReferenceRobotAPI:
    """The per-robot APIs as they were before the per-env tables: every call reads the snapshot afresh."""

    def __init__(self, snapshot: Snapshot, env: int) -> None:
        self._s, self._e = snapshot, env

    def _robot(self, robot_id) -> int:
        i = int(robot_id)
        if not 0 <= i < self._s.n_robots:
            raise IndexError(f"robot_id {robot_id} out of range 0..{self._s.n_robots - 1}")
        return i

    def get_neighbor_id_list(self, robot_id):
        i = self._robot(robot_id)
        return [int(j) for j, ok in zip(self._s.neighbor_ids[self._e, i], self._s.neighbor_mask[self._e, i]) if ok]

    def get_robot_position_and_velocity(self, robot_id):
        i = self._robot(robot_id)
        return self._s.position[self._e, i].copy(), self._s.velocity[self._e, i].copy()

    def get_target_cell_position(self, robot_id):
        return self._s.target_cell[self._e, self._robot(robot_id)].copy()

    def is_within_target_region(self, robot_id):
        return bool(self._s.in_region[self._e, self._robot(robot_id)])

    def get_unoccupied_cells_position(self, robot_id):
        i = self._robot(robot_id)
        return self._s.cell_pos[self._e, i][self._s.cell_mask[self._e, i]].copy()


API_NAMES = [n for n in vars(ReferenceRobotAPI) if not n.startswith("_")]


def reference_raw(program, snapshot: Snapshot, reverse: bool = False) -> np.ndarray:
    """The per-robot loop as it was: the function called for each robot of each env, its output converted."""
    namespace, _ = api_namespace(snapshot, "robot", kind=program.kind)
    program.globals.update(namespace)
    tail = (2,) if program.kind == "policy" else ()
    out = np.empty((snapshot.n_envs, snapshot.n_robots, *tail))
    envs, robots = range(snapshot.n_envs), range(snapshot.n_robots)
    for e in reversed(envs) if reverse else envs:
        api = ReferenceRobotAPI(snapshot, e)
        program.globals.update({name: getattr(api, name) for name in API_NAMES})
        program.globals["l_cell"] = float(snapshot.l_cell[e])
        for i in reversed(robots) if reverse else robots:
            value = np.asarray(program.fn(i))
            if program.kind == "reward" and value.shape == (1,):
                value = value.reshape(())
            out[e, i] = value.astype(np.float64)
    return out


def _shuffled_cells(snapshot: Snapshot, seed: int) -> Snapshot:
    """The same state with each robot's cell slots permuted: real cells no longer come first."""
    rng = np.random.default_rng(seed)
    order = rng.permuted(np.broadcast_to(np.arange(snapshot.cell_mask.shape[-1]), snapshot.cell_mask.shape), axis=-1)
    return dataclasses.replace(
        snapshot,
        cell_pos=np.take_along_axis(snapshot.cell_pos, order[..., None], axis=-2),
        cell_mask=np.take_along_axis(snapshot.cell_mask, order, axis=-1),
    )


@pytest.fixture(scope="module")
def states() -> list[Snapshot]:
    """Reset and Mean-shift states, early training states (random actions, a reward r_avoid of its own), robots
    jittered into contact, and cells in shuffled slots."""
    sampled = sample_snapshots(8, seed=5)
    task = AssemblyTask(AssemblyConfig(reward_r_avoid=0.08), n_envs=3)
    task.reset(seed=2)
    g = torch.Generator().manual_seed(0)
    rollout = []
    for _ in range(4):
        task.step(torch.rand(3, 30, 2, generator=g) * 2 - 1)
        rollout.append(snapshot_from_task(task))
    rng = np.random.default_rng(1)
    jittered = [
        dataclasses.replace(
            s,
            position=s.position + rng.normal(0, 0.02, s.position.shape),
            velocity=s.velocity + rng.normal(0, 0.3, s.velocity.shape),
        )
        for s in sampled
    ]
    return sampled + rollout + jittered + [_shuffled_cells(s, 3) for s in sampled]


def test_states_exercise_every_api_branch(states):
    assert any(s.reward_r_avoid is not None for s in states)
    assert any(s.in_region.any() for s in states) and any((~s.in_region).any() for s in states)
    assert any((s.cell_mask[..., 1:] & ~s.cell_mask[..., :-1]).any() for s in states)  # unpacked cells
    assert any((~s.cell_mask).all(-1).any() for s in states)  # robots that sense no unoccupied cell


def test_robot_api_returns_what_reading_the_snapshot_returned(states):
    for s in states[:: len(states) // 4]:
        api = RobotAPI(s)
        for e in range(s.n_envs):
            api.bind(e)
            reference = ReferenceRobotAPI(s, e)
            for i in [*range(s.n_robots), np.int64(3), 4.0, True]:
                for name in API_NAMES:
                    new, old = getattr(api, name)(i), getattr(reference, name)(i)
                    for a, b in zip(new, old) if isinstance(old, tuple) else [(new, old)]:
                        assert type(a) is type(b)
                        if isinstance(b, np.ndarray):
                            assert a.dtype == b.dtype and a.shape == b.shape and a.flags.c_contiguous
                            assert a.tobytes() == b.tobytes()
                        else:
                            assert a == b
                            assert not isinstance(b, list) or all(type(x) is int for x in a)
        for bad in (s.n_robots, -1):
            with pytest.raises(IndexError, match="out of range"):
                api.get_neighbor_id_list(bad)


def test_robot_api_hands_out_fresh_values(states):
    s = states[1]
    api = RobotAPI(s)
    before = [getattr(api, name)(0) for name in API_NAMES]
    p, v = api.get_robot_position_and_velocity(0)
    p += 1.0
    v[:] = 0.0
    api.get_target_cell_position(0)[:] = 9.0
    api.get_unoccupied_cells_position(0)[:] = 9.0
    api.get_neighbor_id_list(0).append(99)
    for name, old in zip(API_NAMES, before):
        new = getattr(api, name)(0)
        for a, b in zip(new, old) if isinstance(old, tuple) else [(new, old)]:
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("bundle", ROBOT_BUNDLES)
def test_robot_bundles_give_what_the_per_robot_reference_gives(bundle, states):
    compiled = load_bundle(bundle, validate=False).compiled
    for program in (compiled._policy, compiled._reward):
        for s in states:
            for reverse in (False, True):
                new = program.raw(s, reverse=reverse)
                assert new.tobytes() == reference_raw(program, s, reverse).tobytes(), (bundle, program.kind, reverse)
    rewards = np.concatenate([compiled.reward(s).ravel() for s in states])
    assert 0 < rewards.mean() < 1  # both outcomes occur


MUTATING_POLICY = """
def robot_policy(robot_id):
    p, v = get_robot_position_and_velocity(robot_id)
    p += v
    ids = get_neighbor_id_list(robot_id)
    ids.append(robot_id)
    cells = get_unoccupied_cells_position(robot_id)
    cells *= 2.0
    target = get_target_cell_position(robot_id)
    target -= p
    total = p + target + len(ids) * 0.01 + (cells.sum(axis=0) if len(cells) else 0.0)
    if robot_id % 3 == 0:
        return [float(total[0]), float(total[1])]
    if robot_id % 3 == 1:
        return total.astype(np.float32)
    return total
"""
ODD_REWARD = """
def compute_reward(robot_id):
    inside = is_within_target_region(robot_id)
    k = robot_id % 5
    if k == 0:
        return inside
    if k == 1:
        return np.float64(inside)
    if k == 2:
        return [int(inside)]
    if k == 3:
        return 1.0 if inside else -0.0
    return len(get_neighbor_id_list(robot_id)) > 1
"""


def test_code_that_changes_what_it_is_given_and_returns_odd_types(states):
    compiled = compile_functions(MUTATING_POLICY, ODD_REWARD, "robot")
    for program in (compiled._policy, compiled._reward):
        for s in states[::3]:
            before = [a.copy() for a in (s.position, s.velocity, s.target_cell, s.cell_pos, s.neighbor_ids)]
            assert program.raw(s).tobytes() == reference_raw(program, s).tobytes(), program.kind
            after = (s.position, s.velocity, s.target_cell, s.cell_pos, s.neighbor_ids)
            assert all(np.array_equal(x, y) for x, y in zip(before, after))  # the snapshot is untouched


def test_bad_output_names_the_env_and_robot(states):
    source = "def compute_reward(robot_id):\n    return 0.5 if robot_id == 7 else 1\n"
    compiled = compile_functions(None, source, "robot")
    bad_shape = compile_functions(None, "def compute_reward(robot_id):\n    return np.zeros(2)\n", "robot")
    with pytest.raises(Exception, match="0 or 1, got 0.5 at index \\(0, 7\\)"):
        compiled.reward(states[0])
    with pytest.raises(Exception, match="shape \\(2,\\) for env 0, robot 0"):
        bad_shape.reward(states[0])


def test_facades_serve_the_numpy_and_math_objects_themselves():
    import math

    from lamarl.functions.safety.namespace import LINALG_NAMES, MATH_FACADE, MATH_NAMES, NP_FACADE, NUMPY_NAMES

    guarded = {"zeros", "ones", "full", "arange", "linspace", "eye", "identity", "tile", "repeat"}
    for name in NUMPY_NAMES:
        value = getattr(NP_FACADE, name)
        assert value is not getattr(np, name) if name in guarded else value is getattr(np, name), name
    assert all(getattr(NP_FACADE.linalg, n) is getattr(np.linalg, n) for n in LINALG_NAMES)
    assert all(getattr(MATH_FACADE, n) is getattr(math, n) for n in MATH_NAMES)
