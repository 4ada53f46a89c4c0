"""Basic APIs, bundled function bundles, bundle files and the `functions` CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.functions.api import BatchedAPI, RobotAPI, api_names, render_api_section
from lamarl.functions.bundle import (
    BundleError,
    check_bundle,
    copy_bundle,
    load_bundle,
    read_meta,
    resolve_bundle,
    sample_snapshots,
    write_bundle,
)
from lamarl.functions.safety import compile_functions
from lamarl.tasks.assembly import AssemblyTask

runner = CliRunner()


@pytest.fixture(scope="module")
def snapshots():
    return sample_snapshots(8, seed=3)


def test_api_section_is_rendered_from_the_code():
    for mode in ("robot", "batched"):
        text = render_api_section(mode)
        cls = RobotAPI if mode == "robot" else BatchedAPI
        for name in api_names(mode):
            assert f"def {name}(" in text
            first_doc_line = getattr(cls, name).__doc__.strip().splitlines()[0]
            assert first_doc_line in text
        assert "r_avoid" in text and "r_sense" in text
    assert "robot_id: int" in render_api_section("robot")
    assert "robot_id" not in render_api_section("batched")


def test_robot_and_batched_apis_report_the_same_state(snapshots):
    snap = snapshots[1]
    batched = BatchedAPI(snap)
    ids, mask = batched.get_neighbor_id_list()
    pos, vel = batched.get_robot_position_and_velocity()
    cells, cell_mask = batched.get_unoccupied_cells_position()
    robot = RobotAPI(snap)
    for env in range(snap.n_envs):
        robot.bind(env)
        for i in range(snap.n_robots):
            assert robot.get_neighbor_id_list(i) == ids[env, i][mask[env, i]].tolist()
            p, v = robot.get_robot_position_and_velocity(i)
            np.testing.assert_array_equal(p, pos[env, i])
            np.testing.assert_array_equal(v, vel[env, i])
            np.testing.assert_array_equal(robot.get_unoccupied_cells_position(i), cells[env, i][cell_mask[env, i]])
            assert robot.is_within_target_region(i) == bool(batched.is_within_target_region()[env, i])
    with pytest.raises(IndexError):
        robot.get_robot_position_and_velocity(snap.n_robots)


def test_target_cell_is_own_position_inside_the_region(snapshots):
    snap = snapshots[1]
    inside = snap.in_region
    assert inside.any() and (~inside).any()
    np.testing.assert_allclose(snap.target_cell[inside], snap.position[inside])
    assert (np.linalg.norm(snap.target_cell[~inside] - snap.position[~inside], axis=-1) > 0).all()


def _perturbed(snapshots, seed: int = 0):
    """Random states: sampled states with robots jittered so that some neighbours come very close."""
    rng = np.random.default_rng(seed)
    out = []
    for snap in snapshots:
        s = snap.select(np.arange(snap.n_envs))
        s.velocity = s.velocity + rng.normal(0, 0.3, s.velocity.shape)
        out.append(s)
    return out


def test_paper_bundle_batched_and_per_robot_agree(snapshots):
    batched = load_bundle("paper", validate=False).compiled
    per_robot = load_bundle("paper-robot", validate=False).compiled
    for snap in snapshots + _perturbed(snapshots):
        np.testing.assert_allclose(batched.policy(snap), per_robot.policy(snap), atol=1e-9)
        np.testing.assert_array_equal(batched.reward(snap), per_robot.reward(snap))
    # the states exercise every branch: some rewards are 1, some robots are repelled
    rewards = np.concatenate([batched.reward(s).ravel() for s in snapshots])
    assert 0 < rewards.mean() < 1


def test_paper_prior_skills_by_hand():
    """Attraction outside the shape, repulsion from a close neighbour, clipping to [-1, 1]."""
    from tests.conftest import make_task

    task = make_task([[0.0, 0.0], [0.05, 0.0], [2.0, 2.0]], cells=[[1.0, 0.0]], l_cell=0.1)
    prior = load_bundle("paper", validate=False).prior_action(task)
    assert prior.shape == (1, 3, 2)
    assert prior.abs().max() <= 1.0
    # robot 2 is far from everyone: pure attraction 2 * unit(target - p), clipped per component
    target = torch.tensor([1.0, 0.0]) - torch.tensor([2.0, 2.0])
    expected = (2.0 * target / target.norm()).clamp(-1, 1)
    torch.testing.assert_close(prior[0, 2], expected)
    # robots 0 and 1 are 0.05 apart (< 2 r_avoid): robot 0 is pushed towards -x harder than attraction pulls +x
    assert prior[0, 0, 0] < 0 < prior[0, 1, 0]


def test_mdr_reward_by_hand():
    """A robot inside the shape at the centre of symmetric unoccupied cells earns 1; off-centre 0."""
    from tests.conftest import make_task

    ring = [[0.2 * np.cos(a), 0.2 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    cells = [[0.0, 0.0]] + ring + [[1.5, 1.5]]
    task = make_task([[0.0, 0.0], [1.5, 1.5]], cells=cells, l_cell=0.1)
    reward = load_bundle("mdr", validate=False).reward(task)
    assert reward.tolist() == [[1.0, 0.0]]  # robot 1 sits on an isolated cell: no unoccupied cell sensed
    task.pos[0, 0] = torch.tensor([0.09, 0.0])
    task.perception = task.perceive()
    assert load_bundle("mdr", validate=False).reward(task)[0, 0] == 0.0


def test_bundle_gives_tensors_for_the_task():
    task = AssemblyTask(n_envs=3)
    task.reset(seed=1)
    bundle = load_bundle("paper")
    assert bundle.check is not None and bundle.check.ok
    prior, reward = bundle.prior_action(task), bundle.reward(task)
    assert prior.shape == (3, 30, 2) and prior.dtype == torch.float32
    assert reward.shape == (3, 30) and set(reward.unique().tolist()) <= {0.0, 1.0}
    mdr = load_bundle("mdr")
    assert not mdr.has_prior
    with pytest.raises(BundleError, match="no prior"):
        mdr.prior_action(task)


def test_bundle_files_round_trip_and_errors(tmp_path):
    src = resolve_bundle("paper")
    meta = read_meta(src)
    out = write_bundle(
        tmp_path / "b",
        policy_source=(src / "policy.py").read_text(),
        reward_source=(src / "reward.py").read_text(),
        meta=meta,
    )
    assert read_meta(out).key_sub_goals == meta.key_sub_goals
    with pytest.raises(BundleError, match="no function bundle"):
        resolve_bundle(tmp_path / "missing")
    (out / "bundle.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        read_meta(out)
    (out / "bundle.json").write_text(json.dumps({"mode": "sideways"}))
    with pytest.raises(BundleError, match="invalid field mode: "):
        read_meta(out)
    (out / "bundle.json").write_text(json.dumps({"mode": "batched"}))
    (out / "reward.py").unlink()
    verdict = check_bundle(out)
    assert not verdict.ok and "no reward.py" in verdict.reasons[0]


def test_functions_cli_new_and_check(tmp_path):
    result = runner.invoke(app, ["functions", "list", "--json"])
    assert result.exit_code == 0
    names = {b["name"] for b in json.loads(result.stdout)["bundles"]}
    assert {"paper", "paper-robot", "mdr"} <= names
    mine = tmp_path / "mine"
    assert runner.invoke(app, ["functions", "new", str(mine), "--from", "paper"]).exit_code == 0
    assert read_meta(mine).provenance["copied_from"] == "paper"
    result = runner.invoke(app, ["functions", "check", str(mine), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["ok"] is True
    # a hostile edit is rejected with a named error and a non-zero exit code
    (mine / "reward.py").write_text("def compute_reward():\n    return ().__class__.__bases__[0]\n")
    result = runner.invoke(app, ["functions", "check", str(mine), "--json"])
    assert result.exit_code == 1
    verdict = json.loads(result.stdout)
    assert not verdict["ok"]
    assert verdict["reasons"][0].startswith("reward.py:2: UnsafeCode")
    with pytest.raises(BundleError, match="not empty"):
        copy_bundle("paper", mine)


def test_compiled_policy_output_contract(snapshots):
    compiled = compile_functions(None, (resolve_bundle("mdr") / "reward.py").read_text(), "batched")
    reward = compiled.reward(snapshots[0])
    assert reward.shape == (snapshots[0].n_envs, snapshots[0].n_robots)
    assert not compiled.has_policy


def test_polygon_shapes():
    from lamarl.errors import ShapeError
    from lamarl.shapes import region_from_polygon

    triangle = region_from_polygon([(0, 0), (2, 0), (1, 1.7)], "triangle")
    assert 350 < triangle.n_cell < 600 and abs(triangle.area - 1.6) < 1e-9
    with pytest.raises(ShapeError, match="at least 3"):
        region_from_polygon([(0, 0), (1, 1)])
