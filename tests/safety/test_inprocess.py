"""The in-process guard (:mod:`lamarl.functions.safety.inprocess`): training's loader and its import boundary."""

from __future__ import annotations

import ast
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from safety_cases import GOOD, ROBOT_REWARD, crowded_snapshot, make_snapshots

import lamarl.functions.safety
from lamarl.functions.api import Snapshot
from lamarl.functions.safety import (
    ContractViolation,
    FunctionRuntimeError,
    ResourceLimit,
    Timeout,
    UnsafeCode,
    compile_functions,
    inprocess,
)

SAFETY_DIR = Path(lamarl.functions.safety.__file__).parent
TRAINING_PATH = ("__init__", "errors", "namespace", "static", "inprocess")


@pytest.fixture(scope="module")
def snapshots() -> list[Snapshot]:
    return make_snapshots()


def test_robot_and_batched_forms_agree(snapshots):
    robot, batched = compile_functions(*GOOD["robot"], "robot"), compile_functions(*GOOD["batched"], "batched")
    for s in [*snapshots, crowded_snapshot()]:
        np.testing.assert_allclose(robot.policy(s), batched.policy(s), atol=1e-12)
        np.testing.assert_array_equal(robot.reward(s), batched.reward(s))
    np.testing.assert_array_equal(robot.reward(crowded_snapshot()), [[0.0, 0.0, 1.0]])


def test_compiled_runtime_error_carries_generated_line(snapshots):
    source = "def scale(x):\n    return x / 0 if x else x[3]\n\n\ndef compute_reward(robot_id):\n    return scale(robot_id)\n"
    fns = compile_functions(None, source, "robot", reward_filename="gen_reward.py")
    with pytest.raises(FunctionRuntimeError) as info:
        fns.reward(snapshots[0])
    err = info.value
    assert err.line == 2 and err.filename == "gen_reward.py"
    assert "TypeError" in err.reason  # robot 0: x[3] on an int
    assert str(err).startswith("gen_reward.py:2: FunctionRuntimeError: TypeError")


def test_compiled_contract_violations(snapshots):
    nan_policy = "def robot_policy():\n    p, v = get_robot_position_and_velocity()\n    return p * np.nan\n"
    half_reward = "def compute_reward():\n    return np.full((n_robots,), 0.5)[None].repeat(2, 0)\n"
    fns = compile_functions(nan_policy, half_reward, "batched")
    with pytest.raises(ContractViolation, match="NaN"):
        fns.policy(snapshots[0])
    with pytest.raises(ContractViolation, match="0 or 1"):
        fns.reward(snapshots[0])
    with pytest.raises(ContractViolation, match="shape"):
        compile_functions(None, "def compute_reward():\n    return np.zeros(3)\n", "batched").reward(snapshots[0])


def test_compiled_policy_is_clipped(snapshots):
    fns = compile_functions("def robot_policy(robot_id):\n    return [5.0, -7]\n", ROBOT_REWARD, "robot")
    action = fns.policy(snapshots[0])
    assert (action[..., 0] == 1.0).all() and (action[..., 1] == -1.0).all()


def test_compiled_wall_guard_stops_a_hang_and_restores_the_alarm(snapshots):
    source = "def compute_reward(robot_id):\n    while True:\n        x = 1\n    return 0\n"
    fns = compile_functions(None, source, "robot", wall_seconds=0.3)
    fired = []
    previous = signal.signal(signal.SIGALRM, lambda *a: fired.append(1))
    signal.setitimer(signal.ITIMER_REAL, 5.0)
    try:
        start = time.monotonic()
        with pytest.raises(Timeout) as info:
            fns.reward(snapshots[0])
        assert time.monotonic() - start < 2.0
        assert info.value.line in (2, 3)
        remaining, _ = signal.getitimer(signal.ITIMER_REAL)
        assert 3.0 < remaining <= 5.0  # the outer timer was re-armed
        assert signal.getsignal(signal.SIGALRM) is not inprocess.raise_timeout
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert fired == []


def test_compiled_outside_main_thread_runs_without_guard(snapshots):
    fns = compile_functions(*GOOD["batched"], "batched")
    out = {}
    thread = threading.Thread(target=lambda: out.update(r=fns.reward(snapshots[0])))
    thread.start()
    thread.join()
    assert out["r"].shape == (2, 30)


def test_compiled_memory_bomb_is_refused_in_process(snapshots):
    fns = compile_functions(None, "def compute_reward():\n    return np.zeros((10**6, 10**6))\n", "batched")
    with pytest.raises(ResourceLimit):
        fns.reward(snapshots[0])


def test_compile_rejects_unsafe_code_before_running():
    with pytest.raises(UnsafeCode):
        compile_functions(None, "import os\ndef compute_reward(robot_id):\n    return 0\n", "robot")


def test_generated_code_cannot_mutate_the_snapshot(snapshots):
    source = "def compute_reward():\n    p, v = get_robot_position_and_velocity()\n    p[:] = 99\n    return np.zeros(p.shape[:2])\n"
    s = snapshots[0]
    before = s.position.copy()
    compile_functions(None, source, "batched").reward(s)
    np.testing.assert_array_equal(s.position, before)


def test_training_path_loads_no_os_layers():
    # a fresh interpreter: loading the training path leaves the child, the OS layers and subprocess out
    # (ctypes cannot be checked this way, numpy itself imports it: see the static test below)
    code = (
        "import json, sys; from lamarl.functions.safety import compile_functions; "
        "print(json.dumps([sorted(m for m in sys.modules if m.startswith('lamarl.functions.safety')), "
        "'subprocess' in sys.modules]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    loaded, has_subprocess = json.loads(out)
    assert loaded == sorted(["lamarl.functions.safety"] + [f"lamarl.functions.safety.{m}" for m in TRAINING_PATH[1:]])
    assert not has_subprocess


@pytest.mark.parametrize("module", TRAINING_PATH)
def test_training_path_imports_no_ctypes_or_subprocess(module):
    # what our own modules import, anywhere in the file (numpy imports ctypes and torch subprocess anyway)
    tree = ast.parse((SAFETY_DIR / f"{module}.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not imported & {"ctypes", "subprocess"}
    ours = {m.rpartition(".")[2] for m in imported if m.startswith("lamarl.functions.safety.")}
    assert ours <= set(TRAINING_PATH), ours
