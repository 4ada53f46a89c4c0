"""Grid sensing (a window of the shape's lattice per robot) and the compiled kernel (numba loops) equal dense
sensing (every robot against every cell, in torch) exactly: every perception field and the observation, on
random states of both layouts, with rotated and shifted shapes, robots far outside, partial resets and shape
switches."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lamarl.errors import ConfigError, ShapeError
from lamarl.shapes import Region, get_shape
from lamarl.sim.distance import root
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask
from lamarl.tasks.sensing import CellLattice, SensingRule, random_keys, sense_dense, sense_grid
from lamarl.tasks.sensing_kernel import sense_grid_kernel, sense_kernel, squared_threshold


def twins(cfg: AssemblyConfig, n_envs: int, seed: int, fast: str = "grid"):
    """A task sensing with ``fast`` (grid, kernel or grid-kernel) and one with torch's dense sensing, reset
    alike."""
    grid = AssemblyTask(cfg, n_envs=n_envs, sensing=fast)
    dense = AssemblyTask(cfg, n_envs=n_envs, sensing="dense")
    assert (grid.lattice is not None) == fast.startswith("grid") and dense.lattice is None
    assert dense._sense_dense is sense_dense and (fast == "grid" or grid._sense_dense is sense_kernel)
    assert grid._sense_grid is (sense_grid_kernel if fast == "grid-kernel" else sense_grid)
    return grid, dense, grid.reset(seed=seed)[0], dense.reset(seed=seed)[0]


def assert_same(grid: AssemblyTask, dense: AssemblyTask, obs_g, obs_d, where: str):
    for name, a in grid.perception.tensors().items():
        if name.startswith("cell_window"):  # the cells tested: a window against every cell, checked below
            continue
        b = getattr(dense.perception, name)
        assert (a is b is None) or torch.equal(a, b), f"{where}: perception.{name} differs"
    assert torch.equal(obs_g, obs_d), f"{where}: observation differs"
    # the window holds every cell within r_sense, at the distance dense sensing measures
    # (window cells are distinct: with the same distances and as many within r_sense, they are all of them)
    p, q, r = grid.perception, dense.perception, grid.config.r_sense
    ok = p.cell_window_ids >= 0
    d_at = torch.gather(q.cell_window_dist, 2, p.cell_window_ids.clamp_min(0))
    assert torch.equal(p.cell_window_dist[ok], d_at[ok]), f"{where}: window distances differ"
    n_w, n_d = (p.cell_window_dist < r).sum(-1), (q.cell_window_dist < r).sum(-1)
    assert torch.equal(n_w, n_d), f"{where}: the window misses a sensed cell"
    if grid.lattice is None:  # the kernel tests every cell too: the same ids and distances
        assert torch.equal(p.cell_window_ids, q.cell_window_ids), f"{where}: window ids differ"
        assert torch.equal(p.cell_window_dist, q.cell_window_dist), f"{where}: distances differ"


@pytest.mark.parametrize("fast", ["grid", "kernel", "grid-kernel"])
@pytest.mark.parametrize("layout", ["official", "paper"])
def test_grid_and_kernel_equal_dense_along_random_rollouts(layout, fast):
    cfg = AssemblyConfig(obs_layout=layout, shapes=("R", "L", "T", "plus", "O"), switch_every=15, max_steps=None)
    grid, dense, obs_g, obs_d = twins(cfg, n_envs=6, seed=3, fast=fast)
    assert_same(grid, dense, obs_g, obs_d, "reset")
    actions = torch.Generator().manual_seed(0)
    inside_seen = outside_seen = 0
    for t in range(60):
        a = torch.rand(6, cfg.n_robots, 2, generator=actions) * 2 - 1
        obs_g, obs_d = grid.step(a)[0], dense.step(a)[0]
        assert_same(grid, dense, obs_g, obs_d, f"step {t}")
        inside_seen += int(grid.perception.in_region.sum())
        outside_seen += int((~grid.perception.in_region).sum())
        if t % 20 == 7:  # partial resets draw new shapes, poses and robots in some envs
            idx = torch.tensor([0, 4])
            obs_g, obs_d = grid.reset(env_index=idx)[0], dense.reset(env_index=idx)[0]
            assert_same(grid, dense, obs_g, obs_d, f"partial reset at {t}")
    assert inside_seen > 0 and outside_seen > 0  # both branches of the nearest-cell search ran


@pytest.mark.parametrize("fast", ["grid", "kernel", "grid-kernel"])
@pytest.mark.parametrize("layout", ["official", "paper"])
def test_grid_and_kernel_equal_dense_for_states_drawn_anywhere(layout, fast):
    """Robots anywhere in the arena and packed on the shape (occupancy, crowded windows), several sizes."""
    for n, seed in ((30, 0), (8, 1), (120, 2)):
        cfg = AssemblyConfig(n_robots=n, obs_layout=layout, shapes=("A", "M", "plus"))
        grid, dense, *_ = twins(cfg, n_envs=3, seed=seed, fast=fast)
        g = torch.Generator().manual_seed(seed)
        half = cfg.physics.arena_half
        for trial in range(4):
            if trial % 2:
                pos = (torch.rand(3, n, 2, generator=g) * 2 - 1) * half
            else:  # on the shape: a robot at a random cell, jittered by up to a cell
                pick = torch.randint(0, 10**6, (3, n), generator=g) % grid.cell_valid.sum(1, keepdim=True)
                pos = torch.gather(grid.cells, 1, pick.unsqueeze(-1).expand(3, n, 2))
                pos = pos + (torch.rand(3, n, 2, generator=g) - 0.5) * grid.l_cell[:, None, None]
            for task in (grid, dense):
                task.pos = pos.clone()
                task.perception = task.perceive()
            assert_same(grid, dense, grid.observation(), dense.observation(), f"n={n} trial {trial}")


@pytest.mark.parametrize("layout", ["official", "paper"])
def test_the_grid_kernel_equals_torch_grid_to_the_last_bit(layout):
    """Every field of the grid kernel's result, the window's distances included, is torch's grid result, on
    a large swarm's shapes (robots inside, on the rim, far outside: the boundary search) and NaN robots."""
    cfg = AssemblyConfig(n_robots=300, obs_layout=layout, shapes=("R", "W", "plus"), max_steps=None)
    task = AssemblyTask(cfg, n_envs=3, sensing="grid")
    task.reset(seed=5)
    g = torch.Generator().manual_seed(5)
    rule = SensingRule(r_avoid=cfg.r_avoid, r_sense=cfg.r_sense, layout=layout, n_hc=cfg.n_hc)
    half = cfg.physics.arena_half
    for trial in range(4):
        pick = torch.randint(0, 10**6, (3, 300), generator=g) % task.cell_valid.sum(1, keepdim=True)
        pos = torch.gather(task.cells, 1, pick.unsqueeze(-1).expand(3, 300, 2))
        pos = pos + (torch.rand(3, 300, 2, generator=g) - 0.5) * task.l_cell[:, None, None] * (1 + 3 * trial)
        pos[:, :40] = (torch.rand(3, 40, 2, generator=g) * 2 - 1) * half  # anywhere, mostly far off the shape
        if trial == 3:
            pos[1, 7] = math.nan
        keys = random_keys(g, 3, task.cells.shape[1], task.device) if layout == "paper" else None
        args = (task.lattice, pos, task.grid_world, task.cells, task.cell_valid, task.l_cell, task.shape_index)
        pose = (torch.cos(task.rotation), torch.sin(task.rotation), task.offset, rule, keys)
        want, got = sense_grid(*args, *pose), sense_grid_kernel(*args, *pose)
        for name, a in want.tensors().items():
            b = getattr(got, name)
            assert a.shape == b.shape and a.dtype == b.dtype, name
            assert torch.equal(a, b) or torch.equal(a.nan_to_num(-1.0), b.nan_to_num(-1.0)), f"{name}, trial {trial}"
        assert bool((want.window_dist[:, :40].amin(-1) >= cfg.r_sense).any())  # the boundary search ran


def test_a_shape_whose_cells_are_not_a_lattice_is_refused_by_grid_sensing():
    r = get_shape("T")
    jittered = Region(name="jitter", cells=r.cells + 0.3 * r.l_cell, l_cell=r.l_cell, grid=r.grid)
    CellLattice([jittered], 0.4, 0.1, torch.device("cpu"))  # a shift keeps the lattice
    shuffled = Region(name="shuffled", cells=r.cells[::-1].copy(), l_cell=r.l_cell, grid=r.grid)
    with pytest.raises(ShapeError, match="numbered row by row"):
        CellLattice([shuffled], 0.4, 0.1, torch.device("cpu"))
    bent = r.cells.copy()
    bent[3] += np.array([0.4, 0.1]) * r.l_cell
    with pytest.raises(ShapeError, match="not a square lattice"):
        CellLattice([Region(name="bent", cells=bent, l_cell=r.l_cell, grid=r.grid)], 0.4, 0.1, torch.device("cpu"))


def test_cells_set_by_hand_are_sensed_densely_and_a_reset_restores_the_shapes():
    task = AssemblyTask(AssemblyConfig(shapes=("T",)), n_envs=2)
    task.reset(seed=0)
    task.set_cells(torch.tensor([[[0.0, 0.0], [0.05, 0.0]]]).expand(2, 2, 2), l_cell=0.05)
    assert task.lattice is None and task.perception.occupied.shape == (2, 2)
    task.reset(seed=1, env_index=[0])  # env 0 gets the configured shape, in every slot it needs; env 1 keeps its cells
    assert int(task.cell_valid[0].sum()) == get_shape("T").n_cell and int(task.cell_valid[1].sum()) == 2
    assert task.perception.occupied.shape == (2, get_shape("T").n_cell)
    task.step(torch.zeros(2, 30, 2))
    with pytest.raises(ConfigError, match="cell_valid"):
        task.set_cells(torch.zeros(2, 3, 2), 0.05, cell_valid=torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ConfigError, match="l_cell"):
        task.set_cells(torch.zeros(2, 3, 2), [0.05, 0.05, 0.05])


@pytest.mark.parametrize("layout", ["official", "paper"])
def test_the_kernel_compares_thresholds_in_float32_as_torch_does(layout):
    """0.7 and 0.35 round down to float32: a cell at exactly float32(0.7) is not sensed, in float32 as in
    torch; a float64 comparison would sense it. Likewise for occupancy at float32(0.35)."""
    cfg = AssemblyConfig(n_robots=2, r_sense=0.7, r_avoid=0.35, n_hc=4, obs_layout=layout, check_feasible=False)
    r_sense, r_avoid = (float(np.float32(x)) for x in (0.7, 0.35))
    assert r_sense < 0.7 and r_avoid < 0.35
    cells = torch.tensor([[[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, 0.0]]])
    tasks = [AssemblyTask(cfg, sensing=s) for s in ("kernel", "dense")]
    for task in tasks:
        task.reset(seed=0)
        task.set_cells(cells, l_cell=0.1)
        task.pos = torch.tensor([[[0.0, r_sense], [2.0, r_avoid]]])  # d = the float32 threshold exactly
        task.perception = task.perceive()
    kernel, dense = (t.perception for t in tasks)
    for name, a in kernel.tensors().items():
        b = getattr(dense, name)
        assert (a is b is None) or torch.equal(a, b), f"perception.{name} differs"
    assert kernel.cell_window_dist[0, 0, 0] == r_sense and kernel.cell_window_dist[0, 1, 3] == r_avoid
    assert 0 not in kernel.free_cell_ids[0, 0].tolist()  # at r_sense exactly: not sensed
    assert not bool(kernel.occupied[0, 3])  # at r_avoid exactly: not occupied


def test_auto_sensing_picks_the_faster_one():
    assert AssemblyTask(AssemblyConfig(shapes=("T",)), sensing="grid").lattice is not None
    assert AssemblyTask(AssemblyConfig(shapes=("T",), r_sense=3.0)).lattice is None
    auto = AssemblyTask(AssemblyConfig(shapes=("T",)))
    assert auto.lattice is None and auto._sense_dense is sense_kernel  # 30 robots: dense, compiled, is faster
    assert AssemblyTask(AssemblyConfig(shapes=("T",)), sensing="dense")._sense_dense is sense_dense
    assert AssemblyTask(AssemblyConfig(n_robots=300, shapes=("T",))).lattice is not None


def test_the_kernel_takes_nan_distances_as_torch_does_and_refuses_bad_keys():
    """A NaN cell (set_cells is given anything) is the nearest, as torch's min has it; the kernel does no
    bounds checks, so it refuses keys that do not fit rather than read past them."""
    rule = SensingRule(r_avoid=0.05, r_sense=0.5, layout="official", n_hc=2)
    cells = torch.tensor([[[math.nan, 0.0], [0.1, 0.0], [0.2, 0.0]]])
    args = (torch.tensor([[[0.1, 0.0]]]), cells, torch.ones(1, 3, dtype=torch.bool), torch.tensor([0.1]))
    kernel, dense = sense_kernel(*args, rule), sense_dense(*args, rule)
    for name, a in kernel.tensors().items():
        b = getattr(dense, name)
        assert torch.equal(a, b) or (name == "window_dist" and torch.equal(a.isnan(), b.isnan())), name
    paper = SensingRule(r_avoid=0.05, r_sense=0.5, layout="paper", n_hc=2)
    with pytest.raises(ValueError, match="int64 keys of shape"):
        sense_kernel(*args, paper, keys=None)
    with pytest.raises(ValueError, match="int64 keys of shape"):
        sense_kernel(*args, paper, keys=torch.zeros(1, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="non-negative int64 keys"):  # they would turn the pick around
        sense_kernel(*args, paper, keys=torch.tensor([[0, -5, 3]]))


def test_a_robot_whose_two_nearest_cells_round_to_one_distance_takes_the_first():
    """Cell 0's squared distance is an ulp above cell 1's, their correctly rounded distances are equal:
    torch's min over the distances picks cell 0, and so must the kernel, which compares squares."""
    cells = torch.tensor([[[0.19341542, 0.05089673], [0.19892366, 0.020721458], [1.0, 1.0]]])
    squares = (cells * cells).sum(-1)[0]
    assert squares[0] > squares[1] and torch.equal(squares[:2].double().sqrt().float(), squares[[1, 1]].sqrt())
    rule = SensingRule(r_avoid=0.05, r_sense=0.5, layout="official", n_hc=2)
    args = (torch.zeros(1, 1, 2), cells, torch.ones(1, 3, dtype=torch.bool), torch.tensor([0.1]))
    assert int(sense_dense(*args, rule).target_id) == 0
    assert int(sense_kernel(*args, rule).target_id) == 0


@pytest.mark.parametrize("r", [0.1, 0.13, 0.2, 0.26, 0.4, 0.7, 1e-3, 3.0, 123.456])
def test_a_squared_threshold_decides_as_the_rounded_root_does(r):
    """sqrt(x) < r exactly when x < squared_threshold(r), for every float32 x near the threshold (numpy's
    float32 root is correctly rounded, as the kernels' and lamarl.sim.distance's are)."""
    t = squared_threshold(r)
    xs = [t]
    for direction in (0.0, np.inf):
        x = t
        for _ in range(40):
            x = np.nextafter(x, np.float32(direction))
            xs.append(x)
    xs = np.array(xs, dtype=np.float32)
    assert np.array_equal(np.sqrt(xs) < np.float32(r), xs < t)
    assert torch.equal(root(torch.from_numpy(xs)) < float(np.float32(r)), torch.from_numpy(xs < t))


def test_a_squared_threshold_of_no_distance_admits_none():
    assert squared_threshold(0.0) == 0.0 and squared_threshold(-1.0) == 0.0 and squared_threshold(math.nan) == 0.0
    assert squared_threshold(math.inf) == np.inf


def test_the_kernel_computes_its_distances_when_read_for_the_state_it_sensed():
    cfg = AssemblyConfig(shapes=("R",), obs_layout="official", max_steps=None)
    task = AssemblyTask(cfg, n_envs=2, sensing="kernel")
    task.reset(seed=1)
    p = task.perception
    rule = SensingRule(r_avoid=cfg.r_avoid, r_sense=cfg.r_sense, layout=cfg.obs_layout, n_hc=cfg.n_hc)
    want = sense_dense(task.pos, task.cells, task.cell_valid, task.l_cell, rule).window_dist
    assert "cell_window_dist" not in p.__dict__  # not computed yet
    task.pos.add_(0.25)  # the caller moves the robots in place afterwards
    assert torch.equal(p.cell_window_dist, want)


@pytest.mark.parametrize("sensing", ["kernel", "dense", "grid", "grid-kernel"])
def test_a_task_pickles_and_deep_copies_with_its_own_distances(sensing):
    """The perception's distances are computed when read: by an object, not a closure, so that a task
    pickles, and a deep copy's partial reset leaves the original's distances alone."""
    import copy
    import pickle

    task = AssemblyTask(AssemblyConfig(shapes=("R", "T"), obs_layout="official", max_steps=None), 2, sensing=sensing)
    task.reset(seed=0)
    before = task.perception.cell_window_dist.clone()
    clone = copy.deepcopy(task)
    clone.reset(seed=1, env_index=[0])
    assert torch.equal(task.perception.cell_window_dist, before)
    again = pickle.loads(pickle.dumps(task))
    assert torch.equal(again.perception.cell_window_dist, before)
    task.reset(seed=2, env_index=[1])  # a partial reset merges the rows (the kernel's: still to be computed)
    assert torch.equal(task.perception.cell_window_dist, task.perceive().cell_window_dist)


def test_the_kernels_refuse_shapes_they_would_read_past():
    rule = SensingRule(r_avoid=0.05, r_sense=0.5, layout="official", n_hc=2)
    pos, cells = torch.zeros(2, 1, 2), torch.tensor([[[0.1, 0.0], [0.3, 0.0]]])  # one env of cells for two
    with pytest.raises(ValueError, match=r"cells \[E, C, 2\]"):
        sense_kernel(pos, cells, torch.ones(1, 2, dtype=torch.bool), torch.tensor([0.1]), rule)
    with pytest.raises(ValueError, match="0 slots"):
        sense_kernel(pos[:1], cells[:, :0], torch.ones(1, 0, dtype=torch.bool), torch.tensor([0.1]), rule)
    task = AssemblyTask(AssemblyConfig(shapes=("R",)), 1)
    with pytest.raises(ConfigError, match="C >= 1"):
        task.set_cells(torch.zeros(1, 0, 2), l_cell=0.1)


def test_the_set_bytes_are_listed_in_order_whatever_the_runs():
    """The kernel lists a robot's sensed cells a word of eight at a time: runs, single cells, a partial last
    word, nothing and everything."""
    from lamarl.tasks.sensing_kernel import _list_set

    g = np.random.default_rng(0)
    for n in (1, 7, 8, 9, 63, 484):
        for density in (0.0, 0.1, 0.5, 0.97, 1.0):
            mask = np.zeros(8 * ((n + 7) // 8), np.uint8)
            mask[:n] = g.random(n) < density
            if n > 20:
                mask[3:19] = 1  # two whole words and pieces
            out = np.empty(n + 1, np.int32)
            k = _list_set(mask, out)
            assert out[:k].tolist() == np.flatnonzero(mask).tolist(), (n, density)
