"""The child process (:mod:`lamarl.functions.safety.child`): its protocol and its process-group kill."""

from __future__ import annotations

import time

import pytest
from safety_cases import FAST, alive, children_of_me, make_snapshots, sandbox_processes
from sandbox_probe import probe_child

from lamarl.functions.api import Snapshot
from lamarl.functions.safety import Limits, Timeout, check_functions
from lamarl.functions.safety.child import _frame, _read_frames, run_child


@pytest.fixture(scope="module")
def snapshots() -> list[Snapshot]:
    return make_snapshots()


def test_frames_round_trip_and_a_truncated_frame_is_dropped():
    data = _frame(b"L", b'{"layers": []}') + _frame(b"A", bytes(range(10))) + _frame(b"R", b"{}")
    assert _read_frames(data) == [(b"L", b'{"layers": []}'), (b"A", bytes(range(10))), (b"R", b"{}")]
    assert _read_frames(data[:-1]) == [(b"L", b'{"layers": []}'), (b"A", bytes(range(10)))]  # cut by a kill


def test_production_child_runs_no_probe():
    # the probe mode lives in the tests (sandbox_probe.py): a probe request to the real child runs nothing
    run = run_child({"probe": "result = 42"}, FAST, output_cap=1 << 20)
    assert [kind for kind, _ in run.frames] == [b"L"]
    assert run.returncode != 0 and "KeyError" in run.stderr
    assert children_of_me() == []


def test_wall_clock_kill_of_code_that_ignores_signals(snapshots):
    # one long BLAS call cannot be interrupted by the child's own alarm; with the CPU limit above the
    # wall limit only the parent's process-group kill stops it
    source = "def compute_reward():\n    a = np.ones((8000, 8000))\n    b = a @ a\n    return np.zeros((2, 30))\n"
    limits = Limits(wall_seconds=6.0, cpu_seconds=300.0, memory_mb=4096)  # ~1 TFLOP on one thread: many seconds
    start = time.monotonic()
    report = check_functions(None, source, "batched", snapshots[:1], limits)
    assert time.monotonic() - start < limits.wall_seconds + 15.0  # generous for a loaded machine
    assert isinstance(report.errors[0], Timeout) and "killed" in report.errors[0].reason
    assert children_of_me() == []


def test_grandchildren_are_killed_when_seccomp_is_off():
    # without seccomp a fork succeeds; the process-group kill must still leave nothing behind
    probe = "import os, time\npid = os.fork()\nif pid == 0:\n    time.sleep(60)\n    os._exit(0)\nresult = pid\n"
    report = probe_child(probe, FAST, seccomp=False)
    grandchild = report["result"]
    assert isinstance(grandchild, int) and "seccomp" not in report["layers"]
    deadline = time.monotonic() + 15.0
    while alive(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(grandchild)


def test_no_sandbox_processes_left_behind():
    assert children_of_me() == []
    assert sandbox_processes() == []
