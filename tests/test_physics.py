"""Disk-robot physics (lamarl.sim.physics): contacts, walls, velocity clip, semi-implicit Euler.

Authors' constants (docs/authors_code.md#physics): m 1, dt 0.1, body radius 0.035, k_contact 30, walls at +-2.4,
k_wall 100, c_wall 5, per-component velocity clip 0.8.
"""

from __future__ import annotations

import math

import pydantic
import pytest
import torch

from lamarl.jit import kernel
from lamarl.sim.physics import PhysicsConfig, _compiled, contact_forces, integrate, integrate_torch, wall_forces

CFG = PhysicsConfig()
COMPILED = kernel("lamarl.sim.physics_kernel", "integrate_kernel")
# every integration test runs both steps: the dispatching one (the compiled loop on CPU float32) and torch's
STEPS = pytest.mark.parametrize("integrate", [integrate, integrate_torch], ids=["integrate", "torch"])


def t(x):
    return torch.as_tensor(x, dtype=torch.float32)


def test_default_constants_are_the_authors():
    assert (CFG.mass, CFG.dt, CFG.body_radius, CFG.k_contact) == (1.0, 0.1, 0.035, 30.0)
    assert (CFG.arena_half, CFG.k_wall, CFG.c_wall, CFG.v_max) == (2.4, 100.0, 5.0, 0.8)


def test_config_is_validated_and_frozen():
    with pytest.raises(pydantic.ValidationError):
        PhysicsConfig(mass=0.0)
    with pytest.raises(pydantic.ValidationError):
        PhysicsConfig(massss=1.0)  # typo: extra fields are forbidden
    with pytest.raises(pydantic.ValidationError):
        CFG.dt = 0.01


# ---------------------------------------------------------------------------------------------- contacts
def test_contact_pair_hand_computed():
    pos = t([[[0.0, 0.0], [0.05, 0.0]]])
    f = contact_forces(pos, CFG)
    # overlap = 2*0.035 - 0.05 = 0.02 ; |F| = 30 * 0.02 = 0.6, pushing the robots apart
    torch.testing.assert_close(f, t([[[-0.6, 0.0], [0.6, 0.0]]]))


def test_contact_pair_diagonal_equal_and_opposite():
    d = 0.04
    u = 1.0 / math.sqrt(2.0)
    pos = t([[[1.0, -1.0], [1.0 + d * u, -1.0 + d * u]]])
    f = contact_forces(pos, CFG)
    mag = 30.0 * (0.07 - d)  # 0.9
    torch.testing.assert_close(f[0, 0], t([-mag * u, -mag * u]), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(f[0, 1], -f[0, 0])
    assert float(f[0, 0].norm()) == pytest.approx(0.9, rel=1e-4)


def test_contact_forces_sum_to_zero_in_a_crowd():
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(3, 40, 2, generator=g) * 0.3  # dense: many overlapping pairs
    f = contact_forces(pos, CFG)
    assert float(f.abs().max()) > 0.1  # there are contacts
    torch.testing.assert_close(f.sum(1), torch.zeros(3, 2), atol=1e-5, rtol=0)


def test_contact_force_is_superposition_of_pairs():
    pos = t([[[0.0, 0.0], [0.05, 0.0], [0.0, -0.06]]])
    f = contact_forces(pos, CFG)
    # robot 0: 0.6 from robot 1 along -x, 30*(0.07-0.06)=0.3 from robot 2 along +y
    torch.testing.assert_close(f[0, 0], t([-0.6, 0.3]), atol=1e-5, rtol=1e-4)
    # robots 1 and 2 are 0.078 apart: no contact between them
    torch.testing.assert_close(f[0, 1], t([0.6, 0.0]), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(f[0, 2], t([0.0, -0.3]), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("d", [0.07, 0.0701, 0.1, 1.0])
def test_no_contact_force_beyond_two_body_radii(d):
    pos = t([[[0.0, 0.0], [d, 0.0]]])
    assert torch.count_nonzero(contact_forces(pos, CFG)) == 0


def test_coincident_robots_give_finite_zero_force():
    pos = t([[[0.5, 0.5], [0.5, 0.5]]])
    f = contact_forces(pos, CFG)
    assert torch.isfinite(f).all()
    assert torch.count_nonzero(f) == 0


def test_envs_do_not_interact():
    pos = t([[[0.0, 0.0], [1.0, 1.0]], [[0.0, 0.0], [0.05, 0.0]]])  # only env 1 has a contact
    f = contact_forces(pos, CFG)
    assert torch.count_nonzero(f[0]) == 0
    assert torch.count_nonzero(f[1]) == 4 - 2  # x components only


# ---------------------------------------------------------------------------------------------- walls
def test_wall_spring_and_damping_right_wall():
    pos = t([[[2.39, 0.0]]])
    vel = t([[[0.3, 0.2]]])
    f = wall_forces(pos, vel, CFG)
    # penetration = 0.035 - (2.4 - 2.39) = 0.025 -> spring -100*0.025 = -2.5 ; damping -5*0.3 = -1.5
    # y: not touching a horizontal wall -> 0 (no damping on vy)
    torch.testing.assert_close(f, t([[[-4.0, 0.0]]]), atol=1e-4, rtol=1e-4)


def test_wall_spring_left_wall_and_corner():
    f_left = wall_forces(t([[[-2.38, 0.0]]]), torch.zeros(1, 1, 2), CFG)
    torch.testing.assert_close(f_left, t([[[1.5, 0.0]]]), atol=1e-4, rtol=1e-4)  # 100*(0.035-0.02)
    # bottom-left corner, moving towards it: spring and damping on both axes
    f_corner = wall_forces(t([[[-2.39, -2.38]]]), t([[[-0.1, -0.2]]]), CFG)
    # x: 100*0.025 + 5*0.1 = 3.0 ; y: 100*0.015 + 5*0.2 = 2.5
    torch.testing.assert_close(f_corner, t([[[3.0, 2.5]]]), atol=1e-4, rtol=1e-4)


def test_wall_damping_opposes_velocity_whatever_its_sign():
    # touching the top wall while moving away from it: damping still -c_wall * v_y
    f = wall_forces(t([[[0.0, 2.39]]]), t([[[0.0, -0.4]]]), CFG)
    torch.testing.assert_close(f, t([[[0.0, -2.5 + 2.0]]]), atol=1e-4, rtol=1e-4)


def test_no_wall_force_away_from_walls():
    g = torch.Generator().manual_seed(1)
    pos = (torch.rand(2, 50, 2, generator=g) * 2 - 1) * (2.4 - 0.035 - 1e-3)
    vel = torch.rand(2, 50, 2, generator=g) - 0.5
    assert torch.count_nonzero(wall_forces(pos, vel, CFG)) == 0


@STEPS
def test_walls_hold_a_robot_pushed_outwards(integrate):
    pos = t([[[2.2, -2.2]]])
    vel = torch.zeros(1, 1, 2)
    push = t([[[1.0, -1.0]]])  # full force towards the bottom-right corner, forever
    xs, ys = [], []
    for _ in range(500):
        pos, vel = integrate(pos, vel, push, CFG)
        xs.append(float(pos[0, 0, 0]))
        ys.append(float(pos[0, 0, 1]))
    # The penalty wall (k 100 at dt 0.1) lets the centre cross the wall line for a step or two on impact
    # (2.41 here, see the next test); at most 2.4 - 0.035 + v_max dt = 2.445 m.
    assert max(xs) <= 2.445 + 1e-4 and min(ys) >= -2.445 - 1e-4
    # after the impact the robot is back inside and never leaves again
    assert max(xs[10:]) < 2.4 and min(ys[10:]) > -2.4
    # equilibrium: k_wall * e = 1 N -> e = 0.01 -> centre at 2.4 - 0.035 + 0.01 = 2.375
    torch.testing.assert_close(pos, t([[[2.375, -2.375]]]), atol=2e-4, rtol=0)
    assert float(vel.abs().max()) < 1e-3


@STEPS
def test_wall_impact_at_full_speed_by_hand(integrate):
    # just outside the contact band (2.365), at v_max, pushed outwards
    pos, vel, push = t([[[2.364, 0.0]]]), t([[[0.8, 0.0]]]), t([[[1.0, 0.0]]])
    pos, vel = integrate(pos, vel, push, CFG)
    # no wall force yet; v stays clipped at 0.8 -> x = 2.444 (centre beyond the wall line)
    torch.testing.assert_close(pos[0, 0, 0], t(2.444), atol=1e-5, rtol=0)
    pos, vel = integrate(pos, vel, push, CFG)
    # pen 0.079: F = 1 - 7.9 - 5*0.8 = -10.9 -> v = -0.29 -> x = 2.415
    torch.testing.assert_close(vel[0, 0, 0], t(-0.29), atol=1e-4, rtol=0)
    torch.testing.assert_close(pos[0, 0, 0], t(2.415), atol=1e-4, rtol=0)
    pos, vel = integrate(pos, vel, push, CFG)
    # pen 0.05: F = 1 - 5 + 5*0.29 = -2.55 -> v = -0.545 -> x = 2.3605 (back inside)
    torch.testing.assert_close(vel[0, 0, 0], t(-0.545), atol=1e-4, rtol=0)
    torch.testing.assert_close(pos[0, 0, 0], t(2.3605), atol=1e-4, rtol=0)


# ---------------------------------------------------------------------------------------------- integration
@STEPS
def test_semi_implicit_euler_one_step_by_hand(integrate):
    pos = t([[[0.1, -0.2]]])
    vel = t([[[0.3, 0.1]]])
    act = t([[[0.5, -1.0]]])
    p1, v1 = integrate(pos, vel, act, CFG)
    # v' = v + a dt = (0.35, 0.0) ; p' = p + v' dt = (0.135, -0.2)   (new velocity, not the old one)
    torch.testing.assert_close(v1, t([[[0.35, 0.0]]]))
    torch.testing.assert_close(p1, t([[[0.135, -0.2]]]))


@STEPS
def test_mass_and_dt_enter_the_step(integrate):
    cfg = PhysicsConfig(mass=2.0, dt=0.2)
    p1, v1 = integrate(t([[[0.0, 0.0]]]), t([[[0.1, 0.0]]]), t([[[1.0, 0.5]]]), cfg)
    # v' = (0.1 + 0.5*0.2, 0 + 0.25*0.2) = (0.2, 0.05) ; p' = v' * 0.2 = (0.04, 0.01)
    torch.testing.assert_close(v1, t([[[0.2, 0.05]]]))
    torch.testing.assert_close(p1, t([[[0.04, 0.01]]]))


@STEPS
def test_velocity_clip_is_per_component(integrate):
    pos = torch.zeros(1, 1, 2)
    p1, v1 = integrate(pos, t([[[0.75, -0.75]]]), t([[[1.0, -1.0]]]), CFG)
    # 0.85 -> 0.8 on each axis: speed 0.8*sqrt(2) > 0.8 is allowed (component clip, not norm clip)
    torch.testing.assert_close(v1, t([[[0.8, -0.8]]]))
    torch.testing.assert_close(p1, t([[[0.08, -0.08]]]))
    _, v2 = integrate(pos, t([[[0.5, 0.0]]]), t([[[1.0, 0.0]]]), CFG)
    torch.testing.assert_close(v2, t([[[0.6, 0.0]]]))  # below the clip: untouched


@STEPS
def test_contact_enters_integration(integrate):
    pos = t([[[0.0, 0.0], [0.05, 0.0]]])
    p1, v1 = integrate(pos, torch.zeros(1, 2, 2), torch.zeros(1, 2, 2), CFG)
    # F = -+0.6 -> v = -+0.06 -> p moves by -+0.006
    torch.testing.assert_close(v1, t([[[-0.06, 0.0], [0.06, 0.0]]]), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(p1, t([[[-0.006, 0.0], [0.056, 0.0]]]), atol=1e-6, rtol=1e-5)


@STEPS
def test_integrate_does_not_modify_inputs_and_keeps_shape(integrate):
    pos = torch.rand(4, 7, 2)
    vel = torch.rand(4, 7, 2) - 0.5
    act = torch.rand(4, 7, 2) * 2 - 1
    pos0, vel0 = pos.clone(), vel.clone()
    p1, v1 = integrate(pos, vel, act, CFG)
    assert p1.shape == (4, 7, 2) and v1.shape == (4, 7, 2)
    torch.testing.assert_close(pos, pos0, rtol=0, atol=0)
    torch.testing.assert_close(vel, vel0, rtol=0, atol=0)


@pytest.mark.skipif(COMPILED is None, reason="numba is not installed")
@pytest.mark.parametrize("spread", [0.25, 0.6, 2.45])
def test_the_compiled_step_is_the_torch_step_within_float32_rounding(spread):
    """Crowds where robots touch several others at once and robots pressed into the walls: the loop
    sums a robot's contacts in index order, torch in its own, so the last bit may differ."""
    g = torch.Generator().manual_seed(int(spread * 100))
    pos = (torch.rand(64, 30, 2, generator=g) * 2 - 1) * spread
    vel = torch.rand(64, 30, 2, generator=g) * 1.6 - 0.8
    act = torch.rand(64, 30, 2, generator=g) * 2 - 1
    assert _compiled(pos, vel, act, "auto")
    p_torch, v_torch = integrate_torch(pos, vel, act, CFG)
    p_loop, v_loop = COMPILED(pos, vel, act, CFG)
    assert bool((contact_forces(pos, CFG) != 0).any())  # contacts happened
    torch.testing.assert_close(p_loop, p_torch, atol=3e-7, rtol=0)
    torch.testing.assert_close(v_loop, v_torch, atol=3e-7, rtol=0)


def test_the_step_falls_back_to_torch_where_the_loop_cannot_serve():
    pos = torch.rand(1, 5, 2, requires_grad=True)
    vel, act = torch.zeros(1, 5, 2), torch.zeros(1, 5, 2)
    assert not _compiled(pos, vel, act, "auto")  # a gradient is wanted
    p1, _ = integrate(pos, vel, act, CFG)
    p1.sum().backward()
    assert pos.grad is not None
    assert not _compiled(pos.detach().double(), vel.double(), act.double(), "auto")  # float64
    assert not _compiled(pos.detach(), vel, act, "list")  # the neighbour list's contacts


def test_broadcast_shapes_take_the_torch_step():
    """The loop neither broadcasts nor checks bounds: an action or velocity of another shape goes to torch."""
    g = torch.Generator().manual_seed(7)
    pos = torch.rand(8, 10, 2, generator=g) * 0.4
    vel = torch.rand(8, 10, 2, generator=g) - 0.5
    one_action = torch.full((1, 10, 2), 0.5)
    for v, a in ((vel, one_action), (vel, torch.tensor([0.5, 0.5])), (vel[:1], one_action.expand(8, 10, 2))):
        assert not _compiled(pos, v, a, "auto")
        p1, v1 = integrate(pos, v, a, CFG)
        p2, v2 = integrate_torch(pos, v, a, CFG)
        assert torch.equal(p1, p2) and torch.equal(v1, v2) and p1.shape == (8, 10, 2)
