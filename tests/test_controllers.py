"""Hand-written controllers (Mean-shift, rule, random): hand-computed commands and closed-loop checks."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import make_task

from lamarl.controllers import (
    MeanShiftConfig,
    MeanShiftController,
    RandomController,
    RuleConfig,
    RuleController,
    cosine_kernel,
)
from lamarl.controllers.terms import equality_r_avoid
from lamarl.evaluate import evaluate_shapes
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask


def close(a, b, atol=1e-5):
    torch.testing.assert_close(
        torch.as_tensor(a, dtype=torch.float32), torch.as_tensor(b, dtype=torch.float32), atol=atol, rtol=0
    )


def rho(d, r=0.4):
    return 0.5 * (1.0 + math.cos(math.pi * d / r))


def test_cosine_kernel():
    d = torch.tensor([0.0, 0.1, 0.2, 0.4, 0.5])
    close(cosine_kernel(d, 0.4), [1.0, rho(0.1), 0.5, 0.0, 0.0])


def test_equality_r_avoid():
    task = AssemblyTask(AssemblyConfig(shapes="R"), n_envs=2)
    task.reset(seed=0)
    # n_cell l_cell^2 = 1.6 m^2 = 30 pi r^2 -> r = 0.13029
    close(equality_r_avoid(task.state).flatten(), [0.130294, 0.130294])
    close(equality_r_avoid(task.state, 0.2).flatten(), [0.2, 0.2])


# ---------------------------------------------------------------------------------------------- output range
@pytest.mark.parametrize(
    "make", [MeanShiftController, RuleController, RandomController], ids=["meanshift", "rule", "random"]
)
def test_output_shape_and_range(make):
    task = AssemblyTask(AssemblyConfig(shapes=("R", "plus")), n_envs=3)
    task.reset(seed=5)
    ctrl = make()
    for _ in range(3):
        a = ctrl(task)
        assert a.shape == (3, 30, 2) and a.dtype == torch.float32
        assert torch.isfinite(a).all()
        assert a.abs().max() <= 1.0
        task.step(a)


def test_random_controller_is_seeded_and_uniform():
    task = AssemblyTask(AssemblyConfig(shapes="R"), n_envs=64)
    task.reset(seed=0)
    a = RandomController()(task)
    task.reset(seed=0)
    b = RandomController()(task)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert a.min() >= -1 and a.max() <= 1
    assert abs(float(a.mean())) < 0.03 and abs(float(a.var()) - 1 / 3) < 0.02  # U(-1, 1): var 1/3


# ---------------------------------------------------------------------------------------------- rule, by hand
def test_rule_entering_outside():
    # alone, outside (only cell 1 m away, beyond r_sense): a = k1 * unit(q - p) - v
    task = make_task([(0.0, 0.0)], [(0.2, 0.1)], [(1.0, 0.0)])
    close(RuleController()(task), [[[0.8, -0.1]]])


def test_rule_exploration_inside():
    # inside (cell under the robot, occupied by it); free cells c1 (0.2, 0) and c2 (0, -0.3)
    task = make_task([(0.0, 0.0)], cells=[(0.02, 0.0), (0.2, 0.0), (0.0, -0.3)])
    w1, w2 = rho(0.2), rho(0.3)
    expected = torch.tensor([w1 * 0.2, -w2 * 0.3]) / (w1 + w2)  # psi-weighted mean offset
    close(RuleController(RuleConfig(k_explore=1.0))(task), expected.view(1, 1, 2))
    close(RuleController()(task), [[[1.0, -1.0]]])  # k2 = 15 saturates both components


def test_rule_spring_and_consensus():
    # two robots inside (a cell under each, both occupied -> no listed cells), 0.15 apart
    task = make_task([(0.0, 0.0), (0.15, 0.0)], [(0.0, 0.04), (0.0, -0.04)], [(0.0, 0.0), (0.15, 0.0)])
    # collision distance 2*0.1: spring -17 (0.2/0.15 - 1)(p_j - p_i) = -0.85 ; consensus 5 (v_j - v_i) = -+0.4
    close(RuleController(RuleConfig(r_avoid=0.1))(task), [[[-0.85, -0.4], [0.85, 0.4]]])
    # default: equality r_avoid sqrt(2 * 0.01 / (2 pi)) = 0.056 -> collision distance 0.113 < 0.15, no spring
    close(RuleController()(task), [[[0.0, -0.4], [0.0, 0.4]]])


def test_rule_consensus_only_within_r_sense():
    # r0 at the origin sees r1 (0.3 away) but not r2 (0.5 away); every robot sits on its own cell
    pos = [(0.0, 0.0), (0.3, 0.0), (-0.5, 0.0)]
    task = make_task(pos, [(0.0, 0.0), (0.1, 0.0), (0.5, 0.0)], pos)
    # 5 * mean over sensed neighbours of (v_j - v_i): r0 -> 5 * 0.1 ; r1 -> 5 * (0 - 0.1) ; r2 alone -> 0
    close(RuleController()(task), [[[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0]]])


# ---------------------------------------------------------------------------------------------- Mean-shift, by hand
def test_meanshift_entering_far_from_shape():
    # alone, 2 m from the only cell: grey 1 -> u = 10 * unit = (10, 0), saturated to v_max = 0.8;
    # force = clip(10 (u - v)) = (10 * 0.05, 10 * -0.03)
    task = make_task([(0.0, 0.0)], [(0.75, 0.03)], [(2.0, 0.0)])
    ctrl = MeanShiftController()
    close(ctrl.desired_velocity(task.state), [[[10.0, 0.0]]])
    close(ctrl(task), [[[0.5, -0.3]]])


def test_meanshift_halo_grey_level():
    # 0.3 m outside, halo 0.6 m: grey = 0.5 -> u = 10 * 0.5 * unit = 5 (kernel radius r_sense 0.2: no cell in it)
    task = make_task([(0.0, 0.0)], cells=[(0.0, 0.3)], r_sense=0.2)
    close(MeanShiftController().desired_velocity(task.state), [[[0.0, 5.0]]])
    task = make_task([(0.0, 0.0)], cells=[(0.0, -0.3), (5.0, 5.0)])
    # the cell (0, -0.3) is also within the kernel: fill + explore mean points add 20 * (0, -0.3)
    close(MeanShiftController().desired_velocity(task.state), [[[0.0, -5.0 - 20 * 0.3]]], atol=1e-4)


def test_meanshift_exploration_ignores_own_occupancy():
    # r0 inside at the origin; r1 inside at (0.2, 0.05), 0.206 apart (no avoidance at r_avoid 0.1);
    # cells c0 (0.02, 0) under r0 and c1 (0.2, 0) under r1.
    task = make_task([(0.0, 0.0), (0.2, 0.05)], [(0.0, 0.0), (0.1, 0.0)], [(0.02, 0.0), (0.2, 0.0)])
    ctrl = MeanShiftController(MeanShiftConfig(r_avoid=0.1))
    u = ctrl.desired_velocity(task.state)[0, 0]
    w0, w1 = rho(0.02), rho(0.2)
    m_fill = (w0 * 0.02 + w1 * 0.2) / (w0 + w1)  # x offset of the fill mean point
    m_exp = 0.02  # c1 is occupied by the neighbour; c0 (own cell) stays a candidate
    consensus = 0.1  # mean(v_j - v_i)
    close(u, [5 * m_fill + 15 * m_exp + consensus, 0.0])


@pytest.mark.parametrize("r_avoid", [None, 0.5])  # the equality radius (inside the window) and one beyond r_sense
def test_meanshift_over_the_sensing_window_equals_meanshift_over_all_cells(r_avoid, monkeypatch):
    """Grid sensing hands Mean-shift a window of cells per robot; its command is the one over every cell
    (torch's sums on both sides here; the compiled sums are checked against them below)."""
    import lamarl.controllers.meanshift as meanshift

    monkeypatch.setattr(meanshift, "_compiled", lambda: None)  # the torch path, as at the default 30 robots
    cfg = AssemblyConfig(shapes=("R", "plus"), obs_layout="official")
    ctrl = MeanShiftController(MeanShiftConfig(r_avoid=r_avoid))
    grid, dense = AssemblyTask(cfg, n_envs=3, sensing="grid"), AssemblyTask(cfg, n_envs=3, sensing="dense")
    grid.reset(seed=4), dense.reset(seed=4)
    for _ in range(40):
        a, b = ctrl.desired_velocity(grid.state), ctrl.desired_velocity(dense.state)
        close(a, b, atol=2e-5)
        action = ctrl(dense)
        grid.step(action), dense.step(action)  # the same states on both sides
    assert grid.perception.cell_window_ids.shape[-1] < grid.cells.shape[1]  # a window, not every cell


def test_meanshift_compiled_sums_equal_torchs_on_large_swarms(monkeypatch):
    """Large swarms' grid windows get the compiled exploration sums; they are torch's up to float32 rounding
    (torch's kernel weights 0.5 (1 + cos) lose digits near the kernel's edge, the compiled ones, in float64,
    do not), and the 30-robot default (every cell in the window) keeps torch's own."""
    import lamarl.controllers.meanshift as meanshift

    task = AssemblyTask(AssemblyConfig(n_robots=300, shapes=("R", "W"), max_steps=None), n_envs=2)
    task.reset(seed=1)
    ctrl = MeanShiftController()
    for _ in range(40):  # entering, packed and spreading robots
        task.step(ctrl(task))
    assert task.perception.cell_window_ids.shape[-1] < task.cells.shape[1]
    compiled = ctrl.desired_velocity(task.state)
    calls = []
    real = meanshift._compiled()
    monkeypatch.setattr(meanshift, "_compiled", lambda: calls.append(1) or None)
    torch_sums = ctrl.desired_velocity(task.state)
    close(compiled, torch_sums, atol=2e-3)  # |u| up to ~20 m/s before saturation
    assert float((compiled - torch_sums).abs().median()) < 1e-5
    assert calls and real is not None
    small = AssemblyTask(AssemblyConfig(shapes=("R",)), n_envs=1)
    small.reset(seed=0)
    calls.clear()
    monkeypatch.setattr(meanshift, "_compiled", lambda: calls.append(1) or real)
    ctrl.desired_velocity(small.state)
    assert not calls  # dense window: not even asked


def test_meanshift_avoidance():
    # two robots 0.15 apart, far (3 m) from the only cell; collision distance 2 * 0.1
    task = make_task([(-1.0, 0.0), (-0.85, 0.0)], cells=[(2.0, 0.0)])
    u = MeanShiftController(MeanShiftConfig(r_avoid=0.1, k_avoid=25.0)).desired_velocity(task.state)
    # entering (10, 0) each ; avoidance 25 (0.2/0.15 - 1) = 8.333 along p_i - p_j
    close(u, [[[10.0 - 25 / 3, 0.0], [10.0 + 25 / 3, 0.0]]], atol=1e-4)
    default = MeanShiftController(MeanShiftConfig(r_avoid=0.1)).desired_velocity(task.state)  # k_avoid 5
    close(default, [[[10.0 - 5 / 3, 0.0], [10.0 + 5 / 3, 0.0]]], atol=1e-4)


# ---------------------------------------------------------------------------------------------- closed loop
# A swarm is chaotic and float32 reductions differ between CPUs, so these tests assert what holds by
# design, with margins, over 3 initial states (3 envs of one seeded reset): never an exact count.
@pytest.fixture(scope="module")
def letter_r_runs():
    """Each controller on letter R, 30 robots, 300 steps, 3 initial states, fixed pose (the paper's protocol)."""
    runs = {}
    for name, make in (("meanshift", MeanShiftController), ("rule", RuleController), ("random", RandomController)):
        results, rollouts = evaluate_shapes(
            lambda task, make=make: make(), ["R"], AssemblyConfig(), steps=300, seed=0, n_envs=3
        )
        runs[name] = (results[0], rollouts["R"])
    return runs


def _final(run, steps=100):
    """Per initial state: coverage and M2 averaged over the last ``steps`` steps, colliding pairs summed."""
    return (
        run.coverage[-steps:].double().mean(0),
        run.collisions[-steps:].sum(0),
        run.uniformity[-steps:].double().mean(0),
    )


def test_evaluate_shapes_protocol(letter_r_runs):
    result, run = letter_r_runs["meanshift"]
    assert result.shape == "R" and result.steps == 300 and result.n_envs == 3
    assert run.coverage.shape == (300, 3)
    assert result.m1_mean == pytest.approx(float(run.coverage.double().mean()))
    assert result.collisions_per_step == pytest.approx(float(run.collisions.double().mean()))
    assert result.collisions_entry + result.collisions_edge + result.collisions_interior == result.collisions


def test_meanshift_assembles_letter_r_without_collisions_once_assembled(letter_r_runs):
    # measured here (torch 2.13 CPU): final-100 coverage 0.55-0.57, 0-1 colliding pairs in 100 steps, M2 4-6
    coverage, collisions, m2 = _final(letter_r_runs["meanshift"][1])
    assert (coverage > 0.48).all()
    assert (collisions <= 10).all()  # at most one colliding pair in ten steps, on every initial state
    assert (m2 < 15.0).all()


def test_rule_assembles_letter_r(letter_r_runs):
    # measured here: final-100 coverage 0.55-0.58, 0-1 colliding pairs in 100 steps, M2 4-9
    coverage, collisions, m2 = _final(letter_r_runs["rule"][1])
    assert (coverage > 0.48).all()
    assert (collisions <= 10).all()
    assert (m2 < 20.0).all()


def test_random_is_a_poor_baseline(letter_r_runs):
    # measured here: final-100 coverage 0.015-0.04, 160-300 colliding pairs, M2 1400-1800
    coverage, collisions, m2 = _final(letter_r_runs["random"][1])
    assert (coverage < 0.15).all()
    assert (m2 > 200.0).all()
    assert (collisions > 20).all()
    assert (coverage < _final(letter_r_runs["rule"][1])[0] / 3).all()


# ---------------------------------------------------------------------------------------------- shared terms
def test_shared_terms_push_apart_and_pull_velocities_together():
    from lamarl.controllers.terms import spring_repulsion, velocity_consensus
    from lamarl.sim.neighbours import pair_values, within_radius

    pos = torch.tensor([[[0.0, 0.0], [0.15, 0.0], [2.0, 0.0]]])
    vel = torch.tensor([[[0.0, 0.0], [0.2, 0.0], [0.0, 1.0]]])
    dist = torch.cdist(pos, pos).masked_fill(torch.eye(3, dtype=torch.bool), math.inf)
    other_p, other_v = pair_values(pos, None), pair_values(vel, None)
    # d_c 0.2: (0.2 / 0.15 - 1) = 1/3 along p_i - p_j; the linear spring scales it by d = 0.15
    push = [[[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]]
    close(spring_repulsion(pos, other_p, dist, 0.2, 3.0, unit=True, eps=1e-6), push)
    close(
        spring_repulsion(pos, other_p, dist, 0.2, 3.0, unit=False, eps=1e-8), [[[-0.15, 0.0], [0.15, 0.0], [0.0, 0.0]]]
    )
    # towards the neighbours' mean velocity; r2 has no neighbour within 0.4
    close(velocity_consensus(vel, other_v, dist < 0.4, 2.0), [[[0.4, 0.0], [-0.4, 0.0], [0.0, 0.0]]])
    # the same terms over a neighbour list (robot 2 has no partner: one inf slot)
    ids, d_list = within_radius(pos, 0.4, 2.4)
    assert ids.tolist() == [[[1], [0], [-1]]]
    close(spring_repulsion(pos, pair_values(pos, ids), d_list, 0.2, 3.0, unit=True, eps=1e-6), push)
    close(velocity_consensus(vel, pair_values(vel, ids), d_list < 0.4, 2.0), [[[0.4, 0.0], [-0.4, 0.0], [0.0, 0.0]]])
