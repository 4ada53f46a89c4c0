"""Neighbour lists (lamarl.sim.neighbours) against the pair matrix they replace for large swarms."""

from __future__ import annotations

import math

import pytest
import torch

from lamarl.controllers import MeanShiftController
from lamarl.evaluate import boundary_cells, collision_places
from lamarl.sim.neighbours import (
    neighbours_in_pair_matrix,
    neighbours_in_pair_matrix_torch,
    pair_distances,
    pair_values,
    use_list,
    within_radius,
    within_radius_torch,
)
from lamarl.sim.neighbours_kernel import neighbours_in_pair_matrix as pair_kernel
from lamarl.sim.neighbours_kernel import within_radius_kernel
from lamarl.sim.physics import PhysicsConfig, contact_forces
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask


def brute_force(pos: torch.Tensor, radius: float) -> list[list[set[int]]]:
    """Every j != i with the same distance formula, robot by robot."""
    E, N, _ = pos.shape
    out = []
    for e in range(E):
        delta = pos[e].unsqueeze(0) - pos[e].unsqueeze(1)  # [i, j] = p_j - p_i
        d = torch.sqrt(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1])
        d.fill_diagonal_(float("inf"))
        out.append([set(torch.nonzero(d[i] <= radius).flatten().tolist()) for i in range(N)])
    return out


def random_swarm(E: int, N: int, extent: float, seed: int) -> torch.Tensor:
    """Uniform robots plus a tight clump (many per cell), a few just outside the extent."""
    g = torch.Generator().manual_seed(seed)
    pos = (torch.rand(E, N, 2, generator=g) * 2 - 1) * extent
    pos[:, : N // 4] = torch.randn(E, N // 4, 2, generator=g) * 0.05 + 0.3  # a clump
    pos[:, -3:] = torch.tensor([[extent + 0.02, 0.0], [-extent - 0.03, extent + 0.01], [0.0, -extent - 0.2]])
    return pos


@pytest.mark.parametrize("impl", [within_radius_torch, within_radius_kernel])
@pytest.mark.parametrize("radius", [0.07, 0.4, 1.3])
def test_the_list_holds_exactly_the_robots_within_the_radius_nearest_first(radius, impl):
    pos = random_swarm(3, 200, 2.4, seed=int(radius * 100))
    ids, dist = impl(pos, radius, 2.4)
    truth = brute_force(pos, radius)
    for e in range(3):
        for i in range(200):
            listed = ids[e, i][ids[e, i] >= 0].tolist()
            assert len(listed) == len(set(listed)) and set(listed) == truth[e][i], (e, i)
    assert bool((dist[..., 1:] >= dist[..., :-1]).all())  # sorted, padding (inf) last
    assert bool(torch.isinf(dist[ids < 0]).all()) and bool(torch.isfinite(dist[ids >= 0]).all())
    assert ids.shape[-1] == max(len(s) for env in truth for s in env)  # as wide as the fullest robot needs


def test_the_compiled_list_equals_torchs():
    """The same partners, distances and order: on random swarms with clumps, on a lattice and with
    coincident robots (ties, nearest first by robot id), with a NaN robot (no partners, no one's partner),
    a robot so far that its distances overflow, and pairs exactly at a radius that torch's square root
    rounds down to (a correctly rounded one would not)."""
    cases = [(random_swarm(4, 300, 2.4, seed=s), r) for s in (60, 67, 141) for r in (0.07, 0.4)]
    lattice = torch.stack(torch.meshgrid(torch.arange(12.0), torch.arange(12.0), indexing="ij"), -1)
    cases += [(lattice.reshape(1, -1, 2) * 0.1 - 0.5, 0.1), (torch.zeros(2, 10, 2), 0.4)]
    cases += [(torch.tensor([[[0.0, 0.0], [0.052926868200302124, 0.1756916046142578]]]), 0.1834905743598938)]
    far = torch.tensor([[[0.0, 0.0], [1e30, 0.0], [0.1, 0.0]]])
    cases += [(far, float("inf"))]
    nan = random_swarm(2, 50, 2.4, seed=3)
    nan[1, 3] = float("nan")
    cases += [(nan, 0.4)]
    for k, (pos, radius) in enumerate(cases):
        (ids_t, d_t), (ids_k, d_k) = within_radius_torch(pos, radius, 2.4), within_radius_kernel(pos, radius, 2.4)
        assert torch.equal(ids_t, ids_k) and torch.equal(d_t, d_k), f"case {k}"
        assert torch.equal(within_radius(pos, radius, 2.4)[0], ids_k)  # the CPU default is the kernel
    assert ids_k[1, 3].tolist() == [-1] * ids_k.shape[-1] and not (ids_k[1] == 3).any()  # the NaN robot
    assert within_radius_kernel(torch.zeros(1, 10, 2), 0.4, 2.4)[0][0, 0].tolist() == list(range(1, 10))
    assert within_radius_kernel(far, float("inf"), 2.4)[0][0].tolist() == [[2], [-1], [0]]
    with pytest.raises(TypeError, match="float32"):
        within_radius_kernel(far.double(), 0.4, 2.4)
    with pytest.raises(ValueError, match="extent"):
        within_radius(far, 0.4, 0.0)


def test_a_lonely_robot_gets_an_empty_list_and_values_follow_the_ids():
    pos = torch.tensor([[[0.0, 0.0], [0.1, 0.0], [2.0, 2.0]]])
    ids, dist = within_radius(pos, 0.4, 2.4)
    assert ids.tolist() == [[[1], [0], [-1]]]
    vel = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [3.0, 3.0]]])
    assert pair_values(vel, ids)[0, :2, 0].tolist() == [[0.0, 2.0], [1.0, 0.0]]
    assert pair_values(vel, None).shape == (1, 3, 3, 2)


def test_the_size_rule_and_its_error():
    assert not use_list(30) and use_list(1000) and use_list(30, "list") and not use_list(1000, "dense")
    with pytest.raises(ValueError, match="pairs must be"):
        use_list(30, "sparse")


def test_contact_forces_from_the_list_equal_the_pair_matrix():
    cfg = PhysicsConfig()
    pos = random_swarm(2, 300, 2.4, seed=1)
    pos[:, 5] = pos[:, 6]  # coincident robots: no direction, no force
    dense, listed = contact_forces(pos, cfg, "dense"), contact_forces(pos, cfg, "list")
    assert dense.abs().max() > 1.0  # the clump overlaps
    torch.testing.assert_close(listed, dense, atol=1e-5, rtol=1e-5)


def task_pair(seed: int, steps: int) -> tuple[AssemblyTask, AssemblyTask]:
    """The same 300-robot state under both pair rules, after a few Mean-shift steps (contacts, clumps)."""
    cfg = AssemblyConfig(n_robots=300, shapes=("R",), obs_layout="official", max_steps=None)
    dense = AssemblyTask(cfg, pairs="dense")
    dense.reset(seed=seed)
    ms = MeanShiftController()
    for _ in range(steps):
        dense.step(ms(dense))
    listed = AssemblyTask(cfg, pairs="list")
    listed.reset(seed=seed)
    listed.set_target(dense.shape_index, dense.rotation, dense.offset)
    listed.pos, listed.vel = dense.pos.clone(), dense.vel.clone()
    listed.perception = listed.perceive()
    return dense, listed


def tied_robots(task: AssemblyTask) -> torch.Tensor:
    """``[E, N]`` robots with two partners at the very same distance among their nearest n_hn + 1: top-k
    (the matrix) and the list's id order may rank those two either way."""
    near = torch.sort(task.perception.pair_dist, dim=-1).values[..., : task.config.n_hn + 1]
    return ((near[..., 1:] == near[..., :-1]) & torch.isfinite(near[..., 1:])).any(-1)


@pytest.mark.slow
@pytest.mark.parametrize("seed,steps", [(0, 0), (1, 60)])
def test_a_large_swarm_perceives_and_acts_the_same_from_the_list(seed, steps):
    dense, listed = task_pair(seed, steps)
    assert dense.pairs == "dense" and listed.pairs == "list"
    pd, pl = dense.perception, listed.perception
    # one distance formula: the same pairs on either side of every threshold, the same neighbours but for ties
    differ = (pd.neighbor_ids != pl.neighbor_ids).any(-1)
    assert not (differ & ~tied_robots(dense)).any()
    assert int(pd.n_collision_pairs) == int(pl.n_collision_pairs)
    assert torch.equal(pd.collisions, pl.collisions)
    assert int(pd.n_collision_pairs) > 0 or steps == 0
    ms = MeanShiftController()
    if not differ.any():  # the same neighbours in the same order; Mean-shift's force sums over the same partners
        assert torch.equal(listed.observation(), dense.observation())
        # both give a pair the same distance; only the order of the sums over partners differs
        a_list, a_dense = ms(listed), ms(dense)
        torch.testing.assert_close(a_list, a_dense, atol=1e-5, rtol=0)
        rim = boundary_cells(dense.cells, dense.cell_valid, dense.l_cell)
        assert torch.equal(collision_places(listed.state, rim), collision_places(dense.state, rim))
    for task in (dense, listed):
        task.step(torch.zeros(1, 300, 2))
    torch.testing.assert_close(listed.pos, dense.pos, atol=1e-5, rtol=1e-5)


def test_a_partial_reset_keeps_the_list_whole():
    cfg = AssemblyConfig(n_robots=200, shapes=("R", "L"), max_steps=None)
    task = AssemblyTask(cfg, n_envs=2, pairs="list")
    task.reset(seed=0)
    task.reset(env_index=[1])
    fresh = task.perceive()
    assert torch.equal(task.perception.pair_ids, fresh.pair_ids)
    assert torch.equal(task.perception.pair_dist, fresh.pair_dist)


@pytest.mark.parametrize("extent,radius", [(12.0, 0.4), (16.8, 0.07), (3.0, 0.3), (2.4, 0.4)])
def test_robots_on_cell_boundaries_at_the_radius_are_found(extent, radius):
    """Cell sides dividing the arena exactly (the default arena at 750 or 1470 robots) and pairs just
    within the radius across a boundary: rounding of a cell index must not hide them."""
    g = torch.Generator().manual_seed(3)
    n = 400
    k = torch.randint(0, int(2 * extent / radius), (1, n, 2), generator=g).float()
    jitter = (torch.rand(1, n, 2, generator=g) - 0.5) * 4e-6
    pos = -extent + k * radius + jitter
    pos[0, n // 2 :] = pos[0, : n // 2] + torch.tensor([radius * (1 - 1e-6), 0.0])  # partners just within
    truth = brute_force(pos, radius)
    for impl in (within_radius_torch, within_radius_kernel):
        ids, _ = impl(pos, radius, extent)
        missed = sum(len(truth[0][i] - set(ids[0, i].tolist())) for i in range(n))
        assert missed == 0, impl.__name__
    assert sum(len(s) for s in truth[0]) >= n // 2


@pytest.mark.slow
def test_a_controller_reaching_past_the_list_falls_back_to_every_pair():
    """Mean-shift's avoidance distance (2 x its equality r_avoid, 0.26 m) exceeds a 0.25 m sensing radius,
    the list's reach there: it must still see every robot it avoids."""
    cfg = AssemblyConfig(n_robots=400, shapes=("R",), r_sense=0.25, obs_layout="official", max_steps=None)
    dense, listed = AssemblyTask(cfg, pairs="dense"), AssemblyTask(cfg, pairs="list")
    dense.reset(seed=2)
    listed.reset(seed=2)
    assert listed.perception.pair_reach.tolist() == [0.25] and torch.isinf(dense.perception.pair_reach).all()
    ms = MeanShiftController()
    a_dense, a_list = ms(dense), ms(listed)
    torch.testing.assert_close(a_list, a_dense, atol=1e-5, rtol=0)  # the order of the sums, as above


def test_pair_distances_are_the_lists_and_differentiable():
    g = torch.Generator().manual_seed(8)
    pos = torch.rand(3, 40, 2, generator=g) * 1.5
    d = pair_distances(pos)
    assert torch.isinf(d.diagonal(dim1=1, dim2=2)).all()
    ids, dist = within_radius(pos, 0.3, 2.4)
    listed = torch.gather(d, 2, ids.clamp_min(0)).masked_fill(ids < 0, float("inf"))
    assert torch.equal(listed, dist)  # the same number for the same pair, bit for bit
    wanted = pos.clone().requires_grad_(True)
    pair_distances(wanted).masked_fill(torch.eye(40, dtype=torch.bool), 0.0).sum().backward()
    assert torch.isfinite(wanted.grad).all() and torch.equal(pair_distances(wanted).detach(), d)


def _reference_neighbours(pair, n_slots, r_sense, contact):
    """The four results by their definition, robot by robot in Python (float32 thresholds, as torch's)."""
    E, N, _ = pair.shape
    r, c = torch.tensor(r_sense, dtype=torch.float32), torch.tensor(contact, dtype=torch.float32)
    ids = torch.full((E, N, n_slots), -1, dtype=torch.long)
    collide, n_pairs = torch.zeros(E, N, dtype=torch.bool), torch.zeros(E, dtype=torch.long)
    for e in range(E):
        for i in range(N):
            row = pair[e, i]
            within = sorted((j for j in range(N) if row[j] < r), key=lambda j: (float(row[j]), j))  # -0 == +0
            for h, j in enumerate(within[: min(n_slots, N - 1)]):
                ids[e, i, h] = j
            collide[e, i] = bool((row < c).any())
            n_pairs[e] += int((row[i + 1 :] < c).sum())
    return ids, ids >= 0, collide, n_pairs


@pytest.mark.parametrize("n", [1, 2, 30, 100])
def test_neighbours_in_the_pair_matrix_are_the_nearest_within_r_sense_ties_by_id(n):
    """The compiled pass (ranks for a few candidates, an insertion for many) and torch's sort both give the
    definition: the robots within r_sense, nearest first, equal distances by robot id, NaN never; contacts
    and each env's pair count. Thresholds sit exactly on entries, and rows hold ties, NaN, inf, -0."""
    g = torch.Generator().manual_seed(n)
    pair = pair_distances(torch.rand(4, n, 2, generator=g))
    if n >= 30:
        pair[0, 0, 5] = pair[0, 0, 9] = pair[0, 0, 2] = 0.001  # a three-way tie among the nearest
        pair[0, 1, 3] = math.nan
        pair[1, 2, :] = math.nan
        pair[2, 0, :] = math.inf
        pair[3] = pair[3].round(decimals=1)  # many ties
        pair[1, 0, :4] = torch.tensor([0.0, -0.0, -1.0, -2.0])  # -0 ties +0; negatives order as values
    on_entry = float(pair[3, 0, -1]) if n > 1 else 0.5
    for n_slots in (0, 1, 6, n + 2):
        for r_sense, contact in ((0.4, 0.2), (math.inf, on_entry), (on_entry, on_entry), (0.0, -1.0)):
            want = _reference_neighbours(pair, n_slots, r_sense, contact) if n <= 30 else None
            got = neighbours_in_pair_matrix(pair, n_slots, r_sense, contact)
            torch_got = neighbours_in_pair_matrix_torch(pair, n_slots, r_sense, contact)
            for name, a, b in zip(("ids", "mask", "collide", "n_pairs"), got, torch_got):
                assert a.dtype == b.dtype and torch.equal(a, b), (name, n_slots, r_sense)
            if want is not None:
                for name, a, b in zip(("ids", "mask", "collide", "n_pairs"), got, want):
                    assert torch.equal(a, b), (name, n_slots, r_sense)


def test_neighbours_in_the_pair_matrix_refuse_a_matrix_that_is_not_square():
    pair = pair_distances(torch.rand(1, 3, 2))[:, :, :2]
    with pytest.raises(ValueError, match=r"\[E, N, N\]"):
        neighbours_in_pair_matrix(pair, 6, 0.4, 0.2)
    out = torch.empty(1, 3, 6, dtype=torch.long)
    with pytest.raises(ValueError, match=r"\[E, N, N\]"):
        pair_kernel(pair.contiguous().numpy(), 0.4, 0.2, out.numpy(), out.bool().numpy(),
                    torch.empty(1, 3, dtype=torch.bool).numpy(), torch.empty(1, dtype=torch.long).numpy())  # fmt: skip
