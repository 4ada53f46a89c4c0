"""The deployment rehearsal: robots that each run their own RobotRuntime on their own raw sensing move the
swarm as the batched evaluation does, and a lost message hides the sender from the receiver entirely."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from lamarl.cli import app  # noqa: E402
from lamarl.deploy import RobotRuntime  # noqa: E402
from lamarl.evaluate import evaluate_shapes  # noqa: E402
from lamarl.faults import SensedTask  # noqa: E402
from lamarl.learn.onnx_export import export_onnx  # noqa: E402
from lamarl.learn.policy_file import load_policy  # noqa: E402
from lamarl.rehearsal import OnnxController, RehearsalController, agreement, task_config_of  # noqa: E402


@pytest.fixture(scope="module")
def onnx_file(tmp_path_factory):
    return export_onnx("shipped-real-robots", tmp_path_factory.mktemp("rehearse") / "rr.onnx")["path"]


def test_the_rehearsal_moves_the_swarm_as_the_batched_evaluation_does(onnx_file):
    cfg = task_config_of(onnx_file).model_copy(update={"max_steps": None})
    assert cfg == load_policy("shipped-real-robots").task_config.model_copy(
        update={"shapes": cfg.shapes, "function_r_avoid": None}
    )
    kw = dict(steps=20, seed=5, n_envs=2, record=True)
    rehearsed = evaluate_shapes(lambda t: RehearsalController(onnx_file, 2, cfg.n_robots), ["R", "T"], cfg, **kw)[1]
    batched = evaluate_shapes(lambda t: OnnxController(onnx_file), ["R", "T"], cfg, **kw)[1]
    torch_policy = load_policy("shipped-real-robots")
    by_torch = evaluate_shapes(lambda t: torch_policy, ["R", "T"], cfg, **kw)[1]
    for shape in ("R", "T"):
        assert agreement(rehearsed[shape], batched[shape], 1e-3).steps_equal == 20
        assert agreement(batched[shape], by_torch[shape], 1e-3).steps_equal == 20
        assert (rehearsed[shape].coverage - by_torch[shape].coverage).abs().max() <= 1e-6


def test_a_robot_that_heard_nobody_acts_as_if_alone(onnx_file):
    cfg = task_config_of(onnx_file)
    task = SensedTask(cfg, n_envs=1)
    task.reset(seed=1)
    task.received = torch.zeros(1, cfg.n_robots, cfg.n_robots, dtype=torch.bool)
    action = RehearsalController(onnx_file, 1, cfg.n_robots)(task)
    s, runtime = task.state, RobotRuntime(onnx_file)
    cells = s.cells[0][s.cell_valid[0]].numpy()
    for i in range(cfg.n_robots):
        alone = runtime.act(
            s.position[0, i], s.velocity[0, i], np.zeros((0, 2)), np.zeros((0, 2)), cells, float(s.l_cell[0])
        )
        assert np.allclose(action[0, i].numpy(), alone, atol=1e-6)


def test_rehearse_compares_with_the_batched_run_in_its_json(onnx_file):
    result = CliRunner().invoke(
        app, ["deploy", "rehearse", onnx_file, "--shapes", "T", "--steps", "15", "--compare", "--json"]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    (part,) = doc["batched"]["agreement"]
    assert part["steps_equal"] == part["steps"] == 15 and doc["robots"] == 8
    assert doc["results"][0]["m1_mean"] == pytest.approx(doc["batched"]["results"][0]["m1_mean"], abs=1e-6)


def test_rehearse_refuses_a_setting_the_policy_was_not_exported_for_and_a_broken_file(onnx_file, tmp_path):
    result = CliRunner().invoke(app, ["deploy", "rehearse", onnx_file, "--setting", "simulation"])
    assert result.exit_code != 0 and "exported for r_avoid 0.25" in str(result.exception)
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a model")
    result = CliRunner().invoke(app, ["deploy", "rehearse", str(broken)])
    assert result.exit_code != 0 and "not a readable ONNX model" in str(result.exception)
