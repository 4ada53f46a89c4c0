"""ONNX export and the robot-side runtime: onnxruntime matches torch, and a robot's own observation and action,
built from its own sensing without torch, match the simulator's."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from lamarl.deploy import DeployError, RobotRuntime  # noqa: E402
from lamarl.learn.onnx_export import export_onnx  # noqa: E402
from lamarl.learn.policy_file import load_policy_file, resolve_policy  # noqa: E402
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "policy.onnx"
    return export_onnx("shipped", path)


def test_export_has_dynamic_robots_named_io_and_metadata(exported):
    import onnxruntime

    assert exported["max_abs_error"] <= 1e-5
    session = onnxruntime.InferenceSession(exported["path"])
    (inp,), (out,) = session.get_inputs(), session.get_outputs()
    assert inp.name == "obs" and out.name == "action" and isinstance(inp.shape[0], str)
    meta = {k: json.loads(v) for k, v in session.get_modelmeta().custom_metadata_map.items()}
    assert meta["obs_layout"] == "official" and meta["r_avoid"] == 0.1 and meta["r_sense"] == 0.4
    assert meta["dt"] == 0.1 and meta["obs_dim"] == 192 and "lamarl_version" in meta


def _margin_ok(task: AssemblyTask, e: int, i: int, tol: float = 2e-5) -> bool:
    """False when a distance of robot i sits on a threshold (r_sense, r_avoid, the in-region radius), where
    float32 and float64 may decide differently: a tie at a threshold is not part of the contract."""
    s = task.state
    p = s.position[e].double()
    cells = s.cells[e][s.cell_valid[e]].double()
    dc = (cells - p[i]).norm(dim=-1)
    dp = (p - p[i]).norm(dim=-1)
    dp[i] = math.inf
    cell_to_robot = torch.cdist(cells[dc < task.config.r_sense + tol], p)  # occupancy of the cells robot i senses
    near = [task.config.r_sense, (math.sqrt(2) / 2) * float(s.l_cell[e])]
    return (
        all((dc - t).abs().min() > tol for t in near)
        and (dp - task.config.r_sense).abs().min() > tol
        and (cell_to_robot.numel() == 0 or (cell_to_robot - task.config.r_avoid).abs().min() > tol)
    )


@pytest.mark.parametrize("layout", ["official", "paper"])
def test_a_robot_builds_the_simulators_observation_from_its_own_sensing(exported, layout):
    runtime = RobotRuntime(exported["path"])
    runtime.layout = layout  # the same builder, both layouts (the shipped policy is official)
    cfg = AssemblyConfig(shapes=("R", "L", "plus"), obs_layout=layout, n_hc=300 if layout == "paper" else 80)
    runtime.n_hc, runtime.obs_dim = cfg.n_hc, cfg.obs_dim
    task = AssemblyTask(cfg, n_envs=6)
    obs, _ = task.reset(seed=11)
    for _ in range(40):  # partly assembled: robots inside, outside and on the rim
        obs, *_ = task.step(torch.rand(6, cfg.n_robots, 2) * 2 - 1)
    s = task.state
    checked = 0
    for e in range(6):
        cells = s.cells[e][s.cell_valid[e]].numpy()
        for i in range(cfg.n_robots):
            if not _margin_ok(task, e, i):
                continue
            others = [j for j in range(cfg.n_robots) if j != i]
            mine = runtime.observation(
                s.position[e, i].numpy(),
                s.velocity[e, i].numpy(),
                s.position[e, others].numpy(),
                s.velocity[e, others].numpy(),
                cells,
                float(s.l_cell[e]),
            )
            theirs = obs[e, i].numpy()
            head = cfg.obs_dim - 2 * cfg.n_hc
            np.testing.assert_allclose(mine[:head], theirs[:head], atol=1e-5, err_msg=f"env {e} robot {i}")
            mine_cells, their_cells = mine[head:].reshape(-1, 2), theirs[head:].reshape(-1, 2)
            if layout == "paper":  # a random order by design: the same cells
                mine_cells, their_cells = (c[np.lexsort(c.T[::-1])] for c in (mine_cells, their_cells))
            np.testing.assert_allclose(mine_cells, their_cells, atol=1e-5, err_msg=f"env {e} robot {i}")
            checked += 1
    assert checked >= 170  # of 180 robots: few sit within 2e-5 m of a threshold


def test_the_robots_action_is_the_policys(exported):
    runtime = RobotRuntime(exported["path"])
    actor, header = load_policy_file(resolve_policy("shipped"))
    cfg = AssemblyConfig.model_validate({**header["task"], "max_steps": None})
    task = AssemblyTask(cfg, n_envs=2)
    obs, _ = task.reset(seed=5)
    with torch.no_grad():
        expected = actor(obs.reshape(-1, cfg.obs_dim)).numpy()
    np.testing.assert_allclose(runtime.act_batch(obs.reshape(-1, cfg.obs_dim).numpy()), expected, atol=1e-5)
    s = task.state
    one = runtime.act(
        s.position[0, 0].numpy(),
        s.velocity[0, 0].numpy(),
        s.position[0, 1:].numpy(),
        s.velocity[0, 1:].numpy(),
        s.cells[0][s.cell_valid[0]].numpy(),
        float(s.l_cell[0]),
    )
    np.testing.assert_allclose(one, expected[0], atol=1e-5)


def test_the_runtime_imports_no_torch_and_refuses_bad_input(exported):
    code = "import sys, lamarl.deploy; print('torch' in sys.modules)"
    assert (
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
        == "False"
    )
    runtime = RobotRuntime(exported["path"])
    with pytest.raises(DeployError, match="position"):
        runtime.act([0.0, float("nan")], [0, 0], [], [], [[0, 0]], 0.05)
    with pytest.raises(DeployError, match="velocities"):
        runtime.act([0, 0], [0, 0], [[1, 1]], [], [[0, 0]], 0.05)
    with pytest.raises(DeployError, match=r"\[robots, 192\]"):
        runtime.act_batch(np.zeros((3, 5)))
