"""The shape-assembly task (lamarl.tasks.assembly): observation layout, resets, stepping, errors.

Most tests build a tiny hand-made state with ``conftest.make_task`` (robot positions, velocities and
target cells set directly, then ``task.perception = task.perceive()``) and compare the observation with
values worked out by hand. Default sensing: r_sense 0.4, r_avoid 0.1 (collision < 0.2, occupied < 0.1).
"""

from __future__ import annotations

import math

import pydantic
import pytest
import torch
from conftest import make_task, pairs

from lamarl.controllers import MeanShiftController, RandomController
from lamarl.errors import ConfigError, InfeasibleShape
from lamarl.functions.api import RobotAPI, snapshot_from_task
from lamarl.jit import kernel
from lamarl.shapes import get_shape
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

# Hand-built scene used by several tests (l_cell = 0.1: "inside" = nearest cell closer than 0.0707).
#   r0 (0, 0)    v (0.1, 0)   nearest cell c0 at 0.03 -> inside
#   r1 (0.3, 0)  v (0, 0.2)   nearest cell c2 at 0.08 -> outside
#   r2 (0, 0.15) v (-0.1, 0)  nearest cell c0 at 0.153 -> outside
#   r3 (1, 1)    v (0, 0)     alone (no robot within 0.4); nearest cell c4 at 0.2 -> outside
# Occupied cells (a robot within 0.1): c0 (r0, 0.03) and c2 (r1, 0.08).
POS = [(0.0, 0.0), (0.3, 0.0), (0.0, 0.15), (1.0, 1.0)]
VEL = [(0.1, 0.0), (0.0, 0.2), (-0.1, 0.0), (0.0, 0.0)]
CELLS = [
    (0.03, 0.0),  # c0 occupied by r0
    (0.0, -0.26),  # c1 free; 0.26 from r0, 0.397 from r1, 0.41 from r2
    (0.3, 0.08),  # c2 occupied by r1; 0.31 from r0
    (-0.3, 0.0),  # c3 free; 0.3 from r0
    (1.2, 1.0),  # c4 free; 0.2 from r3
    (1.0, 1.35),  # c5 free; 0.35 from r3
    (1.0, 0.5),  # c6 free; 0.5 from r3 (not sensed)
]


def scene(**cfg):
    return make_task(POS, VEL, CELLS, l_cell=0.1, **cfg)


def close(a, b, atol=1e-6):
    torch.testing.assert_close(
        torch.as_tensor(a, dtype=torch.float32), torch.as_tensor(b, dtype=torch.float32), atol=atol, rtol=0
    )


def as_set(xy, ndigits=5):
    return sorted((round(x, ndigits) + 0.0, round(y, ndigits) + 0.0) for x, y in xy)


# ---------------------------------------------------------------------------------------------- config
def test_observation_dims():
    assert AssemblyConfig().obs_dim == 190  # paper: 6 + 4*6 + 2*80
    assert AssemblyConfig(obs_layout="official").obs_dim == 192  # + target relative velocity
    assert AssemblyConfig(n_hn=3, n_hc=5).obs_dim == 6 + 12 + 10
    task = AssemblyTask(AssemblyConfig(shapes="R"), n_envs=2)
    obs, info = task.reset(seed=0)
    assert obs.shape == (2, 30, 190) and obs.dtype == torch.float32 and torch.isfinite(obs).all()
    task = AssemblyTask(AssemblyConfig(shapes="R", obs_layout="official"), n_envs=2)
    assert task.reset(seed=0)[0].shape == (2, 30, 192)


def test_config_validation():
    assert AssemblyConfig(shapes="R").shapes == ("R",)
    with pytest.raises(pydantic.ValidationError):
        AssemblyConfig(n_robots=0)
    with pytest.raises(pydantic.ValidationError):
        AssemblyConfig(obs_layout="mine")
    with pytest.raises(pydantic.ValidationError):
        AssemblyConfig(r_sence=0.5)  # typo
    with pytest.raises(ConfigError):
        AssemblyTask(AssemblyConfig(shapes="R"), n_envs=0)


def test_infeasible_swarm_is_refused_unless_disabled():
    with pytest.raises(InfeasibleShape, match="at most 40 robots"):  # an explicit size is checked
        AssemblyTask(AssemblyConfig(shapes="R", n_robots=200, area=1.6))
    task = AssemblyTask(AssemblyConfig(shapes="R", n_robots=200, area=1.6, check_feasible=False))
    assert task.reset(seed=0)[0].shape == (1, 200, 190)


@pytest.mark.parametrize("swarm", [dict(n_robots=1000), dict(n_robots=8, r_avoid=0.5, r_sense=0.9), dict(n_robots=3)])
def test_unset_sizes_keep_the_default_density(swarm):
    cfg = AssemblyConfig(shapes="R", **swarm)
    n, r = cfg.n_robots, cfg.r_avoid
    assert cfg.area == pytest.approx(1.6 * (n / 30) * (r / 0.1) ** 2)  # area per robot / r_avoid^2 as at 30, 0.1
    length = math.sqrt(cfg.area / 1.6)
    assert cfg.physics.arena_half == pytest.approx(2.4 * length) and cfg.offset_range == pytest.approx(1.4 * length)
    assert cfg.cell_size == pytest.approx(0.56 * r) and cfg.physics.body_radius == pytest.approx(0.35 * r)
    task = AssemblyTask(cfg)  # feasible without extra flags
    obs, _ = task.reset(seed=0)
    assert obs.shape == (1, n, cfg.obs_dim) and task.pos.abs().max() <= cfg.physics.arena_half
    assert AssemblyConfig.model_validate(cfg.model_dump()) == cfg  # the resolved sizes survive a round trip
    default = AssemblyConfig()
    assert (default.area, default.cell_size, default.physics.arena_half) == (1.6, 0.056, 2.4)
    assert cfg.with_swarm(n_robots=30, r_avoid=0.1, r_sense=0.4).area == pytest.approx(1.6)


def test_a_density_curriculum_draws_each_shape_at_each_area():
    cfg = AssemblyConfig(shapes=("R", "L"), areas=(1.6, 2.4))
    task = AssemblyTask(cfg, n_envs=64)
    assert [r.name for r in task.regions] == ["R", "L", "R", "L"] and cfg.area == 1.6
    sizes = [r.n_cell * r.l_cell**2 for r in task.regions]
    assert sizes[:2] == [pytest.approx(1.6, rel=0.03)] * 2 and sizes[2:] == [pytest.approx(2.4, rel=0.03)] * 2
    task.reset(seed=0)
    drawn = set(task.shape_index.tolist())
    assert drawn == {0, 1, 2, 3}  # 64 envs draw every (shape, area)
    for e in range(64):  # each env's cells are its region's
        assert int(task.cell_valid[e].sum()) == task.regions[int(task.shape_index[e])].n_cell
    assert cfg.with_swarm(n_robots=60).areas is None  # a curriculum does not follow the swarm to another size
    with pytest.raises(pydantic.ValidationError, match="scaling='area'"):
        AssemblyConfig(areas=(2.0,), scaling="height")
    with pytest.raises(pydantic.ValidationError, match="areas.1\n.*greater than 0"):
        AssemblyConfig(areas=(2.0, 0.0))
    with pytest.raises(InfeasibleShape):  # every area is checked
        AssemblyTask(AssemblyConfig(shapes="R", areas=(1.6, 0.5)))


# ---------------------------------------------------------------------------------------------- perception
def test_scene_perception():
    p = scene().perception
    assert p.in_region.tolist() == [[True, False, False, False]]
    assert p.occupied.tolist() == [[True, False, True, False, False, False, False]]
    # only r0-r2 (0.15) are closer than 2 r_avoid = 0.2
    assert p.collisions.tolist() == [[True, False, True, False]]
    assert p.n_collision_pairs.tolist() == [1]
    # nearest first, only within r_sense, -1 padded (3 other robots < n_hn = 6)
    assert p.neighbor_ids[0].tolist() == [
        [2, 1, -1, -1, -1, -1],
        [0, 2, -1, -1, -1, -1],
        [0, 1, -1, -1, -1, -1],
        [-1] * 6,
    ]
    close(p.target_cell[0], [CELLS[0], CELLS[2], CELLS[0], CELLS[4]])


def test_paper_layout_by_hand():
    task = scene()  # n_hn 6, n_hc 80 -> 190
    obs = task.observation()[0]
    assert obs.shape == (4, 190)
    # own absolute position and velocity at 0:4
    close(obs[:, 0:4], [[0, 0, 0.1, 0], [0.3, 0, 0, 0.2], [0, 0.15, -0.1, 0], [1, 1, 0, 0]])
    # r0: neighbour 1 = r2 (0.15 away), neighbour 2 = r1 (0.3 away): (p_j - p_i, v_j - v_i)
    close(obs[0, 4:8], [0.0, 0.15, -0.2, 0.0])
    close(obs[0, 8:12], [0.3, 0.0, -0.1, 0.2])
    close(obs[0, 12:28], torch.zeros(16))  # 4 missing neighbours
    # r1: r0 (0.3) then r2 (0.335)
    close(obs[1, 4:12], [-0.3, 0.0, 0.1, -0.2, -0.3, 0.15, -0.1, -0.2])
    # r3: nobody within r_sense -> all neighbour slots zero
    close(obs[3, 4:28], torch.zeros(24))
    # target: zero inside (r0), nearest cell - p outside
    close(obs[0, 28:30], [0.0, 0.0])
    close(obs[1, 28:30], [0.0, 0.08])
    close(obs[2, 28:30], [0.03, -0.15])
    close(obs[3, 28:30], [0.2, 0.0])
    # unoccupied sensed cells, relative to the robot; occupied c0 (own) and c2 (r1's) are excluded
    cells = obs[:, 30:190]
    assert as_set(pairs(cells[0, :4])) == as_set([(0.0, -0.26), (-0.3, 0.0)])
    close(cells[0, 4:], torch.zeros(156))
    assert as_set(pairs(cells[1, :2])) == as_set([(-0.3, -0.26)])  # c0, c2 occupied; c3 out of range
    close(cells[1, 2:], torch.zeros(158))
    # r3: c4 and c5 (c6 is 0.5 away)
    assert as_set(pairs(cells[3, :4])) == as_set([(0.2, 0.0), (0.0, 0.35)])
    close(cells[3, 4:], torch.zeros(156))


def test_official_layout_by_hand():
    task = scene(obs_layout="official")
    obs = task.observation()[0]
    assert obs.shape == (4, 192)
    close(obs[:, 0:28], scene().observation()[0, :, 0:28])  # same self and neighbour blocks
    # target position 28:30, target relative velocity 30:32: 0 inside, -v outside
    close(obs[0, 28:32], [0, 0, 0, 0])
    close(obs[1, 28:32], [0.0, 0.08, 0.0, -0.2])
    close(obs[2, 28:32], [0.03, -0.15, 0.1, 0.0])
    close(obs[3, 28:32], [0.2, 0.0, 0.0, 0.0])
    cells = obs[:, 32:192]
    # inside (r0): unoccupied sensed cells in cell-index order: c1, c3
    close(cells[0, :4], [0.0, -0.26, -0.3, 0.0])
    close(cells[0, 4:], torch.zeros(156))
    # outside (r1): every sensed cell, occupied ones included, in index order: c0, c1, c2
    close(cells[1, :6], [-0.27, 0.0, -0.3, -0.26, 0.0, 0.08])
    close(cells[1, 6:], torch.zeros(154))
    # outside (r2): c0, c2, c3 (c1 is 0.41 away: not sensed)
    close(cells[2, :6], [0.03, -0.15, 0.3, -0.07, -0.3, -0.15])
    close(cells[2, 6:], torch.zeros(154))
    close(cells[3, :4], [0.2, 0.0, 0.0, 0.35])


@pytest.mark.parametrize("layout", ["paper", "official"])
def test_unoccupied_cells_are_unoccupied_in_both_layouts(layout):
    # r1 and r2 are outside the shape: the authors' observation lists c0 (r0's) and c2 (r1's) to them, but
    # what is reported as *unoccupied* (info, the LLM-facing API) must leave those two out in both layouts
    task = make_task(POS, cells=CELLS, l_cell=0.1, obs_layout=layout)  # at rest: a zero step moves nobody
    info = task.step(torch.zeros(1, 4, 2))[-1]
    free = {0: {1, 3}, 1: {1}, 2: {3}, 3: {4, 5}}  # the sensed cells nobody occupies (c1 is 0.41 from r2)
    for i, expected in free.items():
        assert set(info["unoccupied_cell_ids"][0, i].tolist()) - {-1} == expected, i
    api = RobotAPI(snapshot_from_task(task))
    assert as_set(api.get_unoccupied_cells_position(1).tolist()) == as_set([task.cells[0, 1].tolist()])
    assert as_set(api.get_unoccupied_cells_position(2).tolist()) == as_set([task.cells[0, 3].tolist()])


@pytest.mark.parametrize("layout", ["paper", "official"])
def test_no_listed_unoccupied_cell_is_occupied_during_assembly(layout):
    task = AssemblyTask(AssemblyConfig(shapes="R", obs_layout=layout), n_envs=4)
    task.reset(seed=0)
    ctrl = MeanShiftController()
    for _ in range(40):  # robots inside, on the rim and outside, next to occupied cells
        info = task.step(ctrl(task))[-1]
        ids = info["unoccupied_cell_ids"]
        listed = ids >= 0
        occupied = torch.gather(info["occupied"], 1, ids.clamp_min(0).flatten(1)).view_as(ids)
        assert listed.any() and not occupied[listed].any()


def test_set_target_refreshes_the_perception():
    task = AssemblyTask(AssemblyConfig(shapes=("R", "plus"), obs_layout="official"), n_envs=2)
    task.reset(seed=0)
    for env_index in ([1], None):
        task.set_target(1, 0.5, (0.3, 0.0), env_index=env_index)
        fresh = task.perceive()  # the official pick draws nothing: perceiving again gives the same
        for name, kept in task.perception.tensors().items():
            again = getattr(fresh, name)
            assert (kept is again is None) or torch.equal(kept, again), name


def test_fewer_neighbours_kept_than_in_range():
    task = scene(n_hn=1, n_hc=3)  # 6 + 4 + 6 = 16
    obs = task.observation()[0]
    assert obs.shape == (4, 16)
    close(obs[0, 4:8], [0.0, 0.15, -0.2, 0.0])  # only the nearest of r0's two neighbours
    close(obs[1, 4:8], [-0.3, 0.0, 0.1, -0.2])
    close(obs[3, 4:8], [0, 0, 0, 0])
    assert task.perception.neighbor_ids[0, :, 0].tolist() == [2, 0, 0, -1]


def test_no_neighbour_or_cell_slots():
    task = scene(n_hn=0, n_hc=0)
    obs = task.observation()
    assert obs.shape == (1, 4, 6)
    close(obs[0, 1], [0.3, 0.0, 0.0, 0.2, 0.0, 0.08])


def test_single_robot_task():
    task = make_task([(0.0, 0.0)], [(0.1, 0.2)], [(0.02, 0.0), (0.2, 0.0)], l_cell=0.1)
    obs = task.observation()[0, 0]
    close(obs[:4], [0.0, 0.0, 0.1, 0.2])
    close(obs[4:28], torch.zeros(24))
    close(obs[28:30], [0.0, 0.0])  # inside
    close(obs[30:32], [0.2, 0.0])  # (0.02, 0) is occupied by the robot itself
    assert not task.perception.collisions.any()


def test_inside_test_uses_half_the_cell_diagonal():
    # l_cell 0.1 -> threshold sqrt(2)/2 * 0.1 = 0.0707
    task = make_task([(0.0, 0.0), (1.0, 0.0)], cells=[(0.05, 0.05 - 1e-3), (1.05, 0.0525)], l_cell=0.1)
    assert task.perception.in_region.tolist() == [[True, False]]  # 0.0700 vs 0.0725


def test_occupancy_counts_every_robot_not_only_neighbours():
    # cell c1 is 0.35 from r0 and occupied by r1, which is outside r0's sensing range (0.44 away)
    task = make_task([(0.0, 0.0), (0.44, 0.0)], cells=[(0.01, 0.0), (0.35, 0.0), (0.0, 0.3)], l_cell=0.1)
    assert task.perception.occupied.tolist() == [[True, True, False]]
    assert task.perception.neighbor_ids[0, 0].tolist() == [-1] * 6
    obs = task.observation()[0, 0]
    close(obs[30:34], [0.0, 0.3, 0.0, 0.0])  # only c2


def _ring(n, radius=0.25):
    return [(radius * math.cos(2 * math.pi * k / 12), radius * math.sin(2 * math.pi * k / 12)) for k in range(n)]


def test_official_evenly_spaced_pick():
    # one robot inside (c0 under it is occupied), 11 free cells around it in index order, n_hc = 4:
    # ranks round(k * 10/3) = 0, 3, 7, 10 -> cells 1, 4, 8, 11 (ring angles 0, 90, 210, 300 degrees)
    ring = _ring(11)
    task = make_task([(0.0, 0.0)], cells=[(0.02, 0.0)] + ring, l_cell=0.1, obs_layout="official", n_hc=4)
    assert task.perception.obs_cell_ids[0, 0].tolist() == [1, 4, 8, 11]
    obs = task.observation()[0, 0]
    close(obs[32:40], [c for k in (0, 3, 7, 10) for c in ring[k]])
    # first and last valid cell always kept, deterministic between calls
    task.perception = task.perceive()
    assert task.perception.obs_cell_ids[0, 0].tolist() == [1, 4, 8, 11]


def test_official_pick_lists_all_when_few():
    ring = _ring(3)
    task = make_task([(0.0, 0.0)], cells=[(0.02, 0.0)] + ring, l_cell=0.1, obs_layout="official", n_hc=4)
    assert task.perception.obs_cell_ids[0, 0].tolist() == [1, 2, 3, -1]
    assert task.perception.obs_cell_mask[0, 0].tolist() == [True, True, True, False]


def test_paper_random_subset_when_more_cells_than_slots():
    ring = _ring(11)
    task = make_task([(0.0, 0.0)], cells=[(0.02, 0.0)] + ring, l_cell=0.1, n_hc=4)
    seen = set()
    for _ in range(20):
        task.perception = task.perceive()
        ids = task.perception.obs_cell_ids[0, 0].tolist()
        assert len(set(ids)) == 4 and all(1 <= i <= 11 for i in ids)  # distinct, free, never c0
        seen.add(tuple(sorted(ids)))
        obs = task.observation()[0, 0, 30:]
        close(obs, task.cells[0, ids].reshape(-1))  # robot at the origin: rel == world
    assert len(seen) > 1  # a fresh random subset per step


# ---------------------------------------------------------------------------------------------- reset / step
def _random_run(seed, steps=25, n_envs=2):
    task = AssemblyTask(AssemblyConfig(shapes=("A", "R", "plus")), n_envs=n_envs)
    task.reset(seed=seed)
    ctrl = RandomController()
    traj = [task.pos.clone()]
    obs_log = []
    for _ in range(steps):
        obs, *_ = task.step(ctrl(task))
        traj.append(task.pos.clone())
        obs_log.append(obs)
    return torch.stack(traj), torch.stack(obs_log), task


def test_same_seed_same_trajectory():
    a, obs_a, ta = _random_run(3)
    b, obs_b, tb = _random_run(3)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(obs_a, obs_b, rtol=0, atol=0)
    assert ta.shape_index.tolist() == tb.shape_index.tolist()


def test_different_seeds_differ():
    a, _, ta = _random_run(3, steps=2)
    b, _, tb = _random_run(4, steps=2)
    assert not torch.equal(a[0], b[0])
    assert not torch.equal(ta.cells, tb.cells)


def test_reset_state_ranges():
    task = AssemblyTask(AssemblyConfig(), n_envs=64)  # all 26 letters, random pose
    task.reset(seed=1)
    inner = 2.4 - 0.035
    assert task.pos.abs().max() <= inner + 1e-6
    assert task.vel.abs().max() <= 0.5
    assert (task.elapsed == 0).all()
    valid = task.cell_valid
    # every target lies inside the arena whatever its rotation / offset (offset shrinks for big shapes)
    assert task.cells[valid].abs().max() < 2.4 - 0.05
    assert task.shape_index.unique().numel() > 5
    assert task.rotation.abs().max() <= math.pi


def test_reset_cluster_and_fixed_pose():
    cfg = AssemblyConfig(shapes="R", init_mode="cluster", randomize_pose=False)
    task = AssemblyTask(cfg, n_envs=8)
    task.reset(seed=0)
    spread = task.pos.amax(1) - task.pos.amin(1)
    assert (spread <= 2.0 + 1e-6).all()  # U(-1, 1)^2 around a centre
    region = get_shape("R")
    close(task.cells[0, : region.n_cell], torch.as_tensor(region.cells), atol=1e-6)
    assert (task.rotation == 0).all() and (task.offset == 0).all()


def test_set_target_pose():
    task = AssemblyTask(AssemblyConfig(shapes="R"), n_envs=2)
    task.reset(seed=0)
    task.set_target(0, math.pi / 2, (0.5, -0.25), env_index=[1])
    local = torch.as_tensor(get_shape("R").cells, dtype=torch.float32)
    # rotation by +90 degrees: (x, y) -> (-y, x), then the offset
    expected = torch.stack([-local[:, 1], local[:, 0]], -1) + torch.tensor([0.5, -0.25])
    close(task.cells[1, : len(local)], expected, atol=1e-5)
    with pytest.raises(ConfigError, match="shape index"):
        task.set_target(1)


def _snapshot(task):
    return {k: getattr(task, k).clone() for k in ("pos", "vel", "cells", "shape_index", "elapsed", "rotation")}


@pytest.mark.parametrize("env_index", [[1, 3], torch.tensor([False, True, False, True])])
def test_partial_reset_changes_only_those_envs(env_index):
    task = AssemblyTask(AssemblyConfig(shapes=("A", "R", "plus")), n_envs=4)
    task.reset(seed=0)
    ctrl = RandomController()
    for _ in range(3):
        task.step(ctrl(task))
    before = _snapshot(task)
    obs, info = task.reset(env_index=env_index)
    after = _snapshot(task)
    for key in before:
        for e in (0, 2):
            assert torch.equal(before[key][e], after[key][e]), key
    for e in (1, 3):
        assert not torch.equal(before["pos"][e], after["pos"][e])
        assert not torch.equal(before["vel"][e], after["vel"][e])
    assert after["elapsed"].tolist() == [3, 0, 3, 0]
    close(obs[..., 0:2], task.pos)


def test_partial_reset_bad_index():
    task = AssemblyTask(AssemblyConfig(shapes="R"), n_envs=4)
    task.reset(seed=0)
    with pytest.raises(ConfigError, match="out of range"):
        task.reset(env_index=[4])
    with pytest.raises(ConfigError, match="mask"):
        task.reset(env_index=torch.tensor([True, False]))


def test_step_moves_by_physics_and_observes_new_state():
    task = scene()
    vel0 = task.vel.clone()
    action = torch.zeros(1, 4, 2)
    action[0, 3] = torch.tensor([1.0, -0.5])
    obs, reward, terminated, truncated, info = task.step(action)
    # r3 is free: v' = (0.1, -0.05), p' = (1.01, 0.995)
    close(task.vel[0, 3], [0.1, -0.05])
    close(task.pos[0, 3], [1.01, 0.995])
    close(obs[0, :, 0:2], task.pos[0])
    close(obs[0, :, 2:4], task.vel[0])
    assert reward.shape == (1, 4) and torch.count_nonzero(reward) == 0
    assert terminated.tolist() == [False] and truncated.tolist() == [False]
    assert task.elapsed.tolist() == [1]
    # r0..r2 are > 0.07 apart (no contact) and get no force: they coast, p' = p + v dt
    close(task.vel[0, :3], vel0[0, :3])
    close(task.pos[0, :3], [[0.01, 0.0], [0.3, 0.02], [-0.01, 0.15]])


def test_actions_are_clipped_to_unit_box():
    a, b = scene(), scene()
    big = torch.tensor([[[5.0, -3.0], [0.5, 2.0], [-9.0, 0.0], [1.0, 1.0]]])
    a.step(big)
    b.step(big.clamp(-1, 1))
    torch.testing.assert_close(a.pos, b.pos, rtol=0, atol=0)
    torch.testing.assert_close(a.vel, b.vel, rtol=0, atol=0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_action_is_a_config_error(bad):
    task = AssemblyTask(AssemblyConfig(shapes="R", n_robots=5), n_envs=2)
    task.reset(seed=0)
    action = torch.zeros(2, 5, 2)
    action[1, 2, 0] = bad
    with pytest.raises(ConfigError, match="env 1, robot 2"):
        task.step(action)


@pytest.mark.parametrize("shape", [(5, 2), (1, 5, 2), (2, 4, 2), (2, 5, 3)])
def test_wrong_action_shape_is_a_config_error(shape):
    task = AssemblyTask(AssemblyConfig(shapes="R", n_robots=5), n_envs=2)
    task.reset(seed=0)
    with pytest.raises(ConfigError, match=r"expected \(2, 5, 2\)"):
        task.step(torch.zeros(shape))


def test_info_keys():
    expected = {
        "in_region",
        "collisions",
        "n_collision_pairs",
        "neighbor_ids",
        "target_cell",
        "unoccupied_cell_ids",
        "occupied",
    }
    _, info = AssemblyTask(AssemblyConfig(shapes="R"), n_envs=2).reset(seed=0)
    assert expected <= set(info)
    assert info["occupied"].shape == (2, get_shape("R").n_cell)
    task = scene()
    info = task.step(torch.zeros(1, 4, 2))[-1]
    assert expected <= set(info)
    assert info["collisions"].shape == (1, 4) and info["collisions"].dtype == torch.bool
    assert info["n_collision_pairs"].shape == (1,)
    assert info["neighbor_ids"].shape == (1, 4, 6)
    assert info["unoccupied_cell_ids"].shape == (1, 4, 80)
    assert info["occupied"].shape == (1, 7)


def test_collision_flags_after_step():
    # three robots in a row, 0.15 apart: two colliding pairs, the middle one in both
    task = make_task([(0.0, 0.0), (0.15, 0.0), (0.3, 0.0), (2.0, 2.0)])
    info = task.step(torch.zeros(1, 4, 2))[-1]
    assert info["collisions"].tolist() == [[True, True, True, False]]
    assert info["n_collision_pairs"].tolist() == [2]


def test_reward_fn_sees_the_state_after_the_step():
    seen = []

    def reward_fn(task):
        seen.append(task.elapsed.clone())
        return task.pos[..., 0]

    task = AssemblyTask(AssemblyConfig(shapes="R", n_robots=4), n_envs=2, reward_fn=reward_fn)
    task.reset(seed=0)
    _, reward, *_ = task.step(torch.zeros(2, 4, 2))
    torch.testing.assert_close(reward, task.pos[..., 0])
    assert seen[-1].tolist() == [1, 1]


def test_truncation_after_max_steps():
    task = AssemblyTask(AssemblyConfig(shapes="R", n_robots=4, max_steps=3), n_envs=2)
    task.reset(seed=0)
    flags = [task.step(torch.zeros(2, 4, 2))[3].tolist() for _ in range(3)]
    assert flags == [[False, False], [False, False], [True, True]]
    task.reset(env_index=[0])
    assert task.step(torch.zeros(2, 4, 2))[3].tolist() == [False, True]


def test_sequential_mode_advances_shape_index():
    cfg = AssemblyConfig(shapes=("A", "B", "C"), n_robots=4, area=1.6, switch_every=3, max_steps=None)
    task = AssemblyTask(cfg, n_envs=2)
    task.reset(seed=0)
    task.set_target(
        torch.tensor([0, 2]), rotation=torch.tensor([0.0, 0.3]), offset=torch.tensor([[0.0, 0.0], [0.2, -0.1]])
    )
    rot, off = task.rotation.clone(), task.offset.clone()
    history = []
    for _ in range(7):
        task.step(torch.zeros(2, 4, 2))
        history.append(task.shape_index.tolist())
    # the next shape is the target from step index 3 (the 4th step) on, then again from index 6
    assert history == [[0, 2]] * 3 + [[1, 0]] * 3 + [[2, 1]]
    # the pose is kept and the cells are those of the new shape
    torch.testing.assert_close(task.rotation, rot)
    torch.testing.assert_close(task.offset, off)
    b = torch.as_tensor(get_shape("B").cells, dtype=torch.float32)
    c, s = math.cos(0.3), math.sin(0.3)
    expected = torch.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], -1) + torch.tensor([0.2, -0.1])
    close(task.cells[1, : len(b)], expected, atol=1e-5)
    assert int(task.cell_valid[1].sum()) == len(b)


def test_observation_is_built_once_per_state_and_again_after_any_change():
    task = AssemblyTask(AssemblyConfig(shapes=("R", "L")), n_envs=2)
    task.reset(seed=0)
    obs, *_ = task.step(torch.zeros(2, task.config.n_robots, 2))
    assert task.observation() is obs  # a controller asking after step gets the step's tensor
    fresh = lambda: task._build_observation()
    task.pos[0, 0, 0] += 0.05  # an in-place change of the state
    again = task.observation()
    assert again is not obs and torch.equal(again, fresh())
    again[0, 0, 0] = 99.0  # an in-place change of the returned tensor
    assert torch.equal(task.observation(), fresh()) and task.observation()[0, 0, 0] != 99.0
    task.vel = task.vel + 0.01  # a new velocity tensor
    assert torch.equal(task.observation(), fresh())
    task.reset(seed=3, env_index=[1])  # a partial reset: a new perception
    assert torch.equal(task.observation(), fresh())


@pytest.mark.skipif(kernel("lamarl.tasks.observation_kernel", "observation_kernel") is None, reason="no numba")
@pytest.mark.parametrize("layout", ["paper", "official"])
@pytest.mark.parametrize("n_robots,n_hn", [(30, 6), (4, 6), (1, 6), (30, 0)])
def test_the_compiled_observation_is_torchs_bit_for_bit(layout, n_robots, n_hn):
    """Random rollouts with partial resets, fewer robots than neighbour slots, no slots: the same numbers,
    signed zeros included (a zero mask times a negative difference is -0.0 in both)."""
    cfg = AssemblyConfig(n_robots=n_robots, n_hn=n_hn, obs_layout=layout, shapes=("R", "L"), max_steps=None)
    task = AssemblyTask(cfg, n_envs=3)
    task.reset(seed=4)
    g = torch.Generator().manual_seed(5)
    for t in range(80):
        task.step(torch.rand(3, n_robots, 2, generator=g) * 2 - 1)
        if t == 40:
            task.reset(seed=6, env_index=[0, 2])
        compiled, eager = task._build_observation(), task._observation_torch()
        assert torch.equal(compiled, eager) and torch.equal(compiled.signbit(), eager.signbit()), t


def test_an_observation_of_a_differentiable_state_keeps_its_gradient():
    task = AssemblyTask(AssemblyConfig(n_robots=5, shapes=("R",)), n_envs=1)
    task.reset(seed=0)
    task.pos = task.pos.clone().requires_grad_(True)
    obs = task._build_observation()
    assert obs.requires_grad and torch.equal(obs.detach(), task._observation_torch().detach())


def test_a_line_start_is_the_real_robots_start_at_rest_and_apart():
    cfg = AssemblyConfig(init_mode="line", shapes=("R",)).with_swarm(n_robots=8, r_avoid=0.25, r_sense=0.9)
    task = AssemblyTask(cfg, n_envs=3)
    task.reset(seed=2)
    pos = task.pos
    assert bool((task.vel == 0).all()) and bool((pos[..., 1] == pos[..., :1, 1]).all())  # one horizontal line
    gaps = pos[..., 1:, 0] - pos[..., :-1, 0]
    assert torch.allclose(gaps, torch.full_like(gaps, 2.4 * cfg.r_avoid), atol=1e-5)
    assert int(task.perception.n_collision_pairs.sum()) == 0
    assert bool((pos.abs() <= cfg.physics.arena_half).all())
