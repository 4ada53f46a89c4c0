"""The safe loader: static allow-list, in-process guard, sandboxed child, and the hostile corpus.

``tests/hostile/*.py``: one attack or broken function per file; the header says what must happen::

    # expect: UnsafeCode      (one of UnsafeCode|Timeout|ResourceLimit|ContractViolation|FunctionRuntimeError)
    # mode: robot             (robot|batched)
    # kind: reward            (reward|policy: which function the snippet replaces in a good pair)
"""

from __future__ import annotations

import os
import pickle
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lamarl.functions import sandbox
from lamarl.functions.api import Snapshot, snapshot_from_task
from lamarl.functions.sandbox import (
    CheckReport,
    ContractViolation,
    FunctionError,
    FunctionRuntimeError,
    Limits,
    ResourceLimit,
    Timeout,
    UnsafeCode,
    check_functions,
    compile_functions,
    validate_source,
)
from lamarl.tasks.assembly import AssemblyTask

HOSTILE_DIR = Path(__file__).parent / "hostile"
HOSTILE_FILES = sorted(HOSTILE_DIR.glob("*.py"))
ERROR_TYPES = {c.__name__: c for c in (UnsafeCode, Timeout, ResourceLimit, ContractViolation, FunctionRuntimeError)}
FAST = Limits(wall_seconds=3.0, cpu_seconds=2.0, memory_mb=512)

ROBOT_POLICY = '''
def robot_policy(robot_id: int) -> np.ndarray:
    """Attraction to the target cell plus repulsion from neighbours closer than 2 r_avoid."""
    p, v = get_robot_position_and_velocity(robot_id)
    force = 2.0 * (get_target_cell_position(robot_id) - p)
    for j in get_neighbor_id_list(robot_id):
        q, _ = get_robot_position_and_velocity(j)
        d = p - q
        dist = np.linalg.norm(d)
        if 0 < dist < 2 * r_avoid:
            force += 3.0 * (2 * r_avoid - dist) / dist * d
    return np.clip(force, -1.0, 1.0)
'''
ROBOT_REWARD = '''
def too_close(p, q):
    return np.linalg.norm(p - q) < 2 * r_avoid


def compute_reward(robot_id):
    """1 inside the target region with no neighbour closer than 2 r_avoid, else 0."""
    if not is_within_target_region(robot_id):
        return 0
    p, _ = get_robot_position_and_velocity(robot_id)
    for j in get_neighbor_id_list(robot_id):
        q, _ = get_robot_position_and_velocity(j)
        if too_close(p, q):
            return 0
    return 1
'''
BATCHED_POLICY = '''
GAIN_TARGET = 2.0
GAIN_AVOID = 3.0


def robot_policy():
    p, v = get_robot_position_and_velocity()
    npos, nvel, mask = get_neighbor_position_and_velocity()
    force = GAIN_TARGET * (get_target_cell_position() - p)
    d = p[:, :, None, :] - npos
    dist = np.linalg.norm(d, axis=-1)
    close = mask & (dist < 2 * r_avoid) & (dist > 0)
    push = np.where(close, (2 * r_avoid - dist) / np.maximum(dist, 1e-9), 0.0)
    force = force + GAIN_AVOID * (push[..., None] * d).sum(axis=2)
    return np.clip(force, -1, 1)
'''
BATCHED_REWARD = '''
def compute_reward():
    p, _ = get_robot_position_and_velocity()
    npos, _, mask = get_neighbor_position_and_velocity()
    dist = np.linalg.norm(p[:, :, None, :] - npos, axis=-1)
    collide = (mask & (dist < 2 * r_avoid)).any(axis=-1)
    return (is_within_target_region() & ~collide).astype(float)
'''
GOOD = {"robot": (ROBOT_POLICY, ROBOT_REWARD), "batched": (BATCHED_POLICY, BATCHED_REWARD)}


@pytest.fixture(scope="module")
def snapshots() -> list[Snapshot]:
    task = AssemblyTask(n_envs=2)
    task.reset(seed=0)
    first = snapshot_from_task(task)
    task.step(torch.zeros(task.pos.shape))
    return [first, snapshot_from_task(task).select([1])]


def _crowded_snapshot() -> Snapshot:
    """Hand-made: 1 env, 3 robots all inside the region; robots 0 and 1 collide, robot 2 is alone."""
    pos = np.array([[[0.0, 0.0], [0.1, 0.0], [1.0, 1.0]]])
    ids = np.array([[[1, -1], [0, -1], [-1, -1]]])
    mask = ids >= 0
    cells = np.zeros((1, 3, 1, 2))
    return Snapshot(
        position=pos, velocity=np.zeros_like(pos), neighbor_ids=ids, neighbor_mask=mask, target_cell=pos.copy(),
        in_region=np.ones((1, 3), bool), cell_pos=cells, cell_mask=np.zeros((1, 3, 1), bool),
        l_cell=np.array([0.05]), r_avoid=0.1, r_sense=0.4,
    )  # fmt: skip


def _children_of_me() -> list[int]:
    me, found = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == me:
                found.append(int(entry.name))
    return found


def _sandbox_processes() -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if f"lamarl-sandbox-of-{os.getpid()}".encode() in cmd:  # ours, even when orphaned
                found.append(int(entry.name))
    return found


# ----------------------------------------------------------------------------------------------- good code
@pytest.mark.parametrize("mode", ["robot", "batched"])
def test_good_pair_passes_in_child_and_in_process(mode, snapshots):
    policy_src, reward_src = GOOD[mode]
    report = check_functions(policy_src, reward_src, mode, snapshots)
    assert isinstance(report, CheckReport)
    assert report.ok, report.errors
    for layer in ("ast-allowlist", "minimal-namespace", "child-process", "no-env-secrets", "wall-kill",
                  "rlimit-cpu", "rlimit-as", "rlimit-fsize"):  # fmt: skip
        assert layer in report.layers
    assert report.reward_stats["n_robot_states"] == sum(s.n_envs * s.n_robots for s in snapshots)
    assert 0.0 <= report.reward_stats["fraction_ones"] <= 1.0
    assert report.reward_stats["ones_outside_region"] == 0
    assert 0.0 < report.policy_stats["mean_abs_action"] <= 1.0

    fns = compile_functions(policy_src, reward_src, mode)
    assert fns.mode == mode and fns.has_policy
    for s in snapshots:
        action, reward = fns.policy(s), fns.reward(s)
        assert action.shape == (s.n_envs, s.n_robots, 2) and action.dtype == np.float64
        assert reward.shape == (s.n_envs, s.n_robots) and reward.dtype == np.float64
        assert np.abs(action).max() <= 1.0
        assert set(np.unique(reward)) <= {0.0, 1.0}
        assert not reward[~s.in_region].any()


def test_robot_and_batched_forms_agree(snapshots):
    robot, batched = compile_functions(*GOOD["robot"], "robot"), compile_functions(*GOOD["batched"], "batched")
    for s in [*snapshots, _crowded_snapshot()]:
        np.testing.assert_allclose(robot.policy(s), batched.policy(s), atol=1e-12)
        np.testing.assert_array_equal(robot.reward(s), batched.reward(s))
    np.testing.assert_array_equal(robot.reward(_crowded_snapshot()), [[0.0, 0.0, 1.0]])


def test_reward_only_bundle(snapshots):
    fns = compile_functions(None, ROBOT_REWARD, "robot")
    assert not fns.has_policy
    assert fns.reward(snapshots[0]).shape == (2, 30)
    with pytest.raises(ContractViolation):
        fns.policy(snapshots[0])
    report = check_functions(None, ROBOT_REWARD, "robot", snapshots[:1], FAST)
    assert report.ok and report.policy_stats == {} and report.reward_stats["n_states"] == 1


def test_common_llm_idioms_are_accepted():
    source = '''
"""Module docstring."""
from_the_paper = 0.07  # a module constant
WEIGHTS: list = [1.0, 2.0]


def helper(x, scale=1.0, *rest, **options):
    return [v * scale for v in x if v is not None]


def compute_reward(robot_id: int) -> float:
    """Docstring."""
    _, v = get_robot_position_and_velocity(robot_id)
    cells = get_unoccupied_cells_position(robot_id)
    best = sorted(range(len(cells)), key=lambda k: float(np.sum(cells[k] ** 2)))
    total = 0.0
    for i, w in enumerate(WEIGHTS):
        total += w * i
    assert total >= 0, f"negative total {total:.2f}"
    values = {k: k * 2 for k in range(3)}
    first = next((j for j in get_neighbor_id_list(robot_id) if j != robot_id), None)
    label = "robot " + str(robot_id) + ("" if first is None else " near %d" % first)
    if (n := len(best)) > 0 and values.get(1) == 2 and math.isfinite(np.linalg.norm(v)):
        print("cells", n)
    del values[0]
    return 1 if is_within_target_region(robot_id) and len(cells) > 0 and total > 0 else 0
'''
    validate_source(source, "reward.py", "robot", "reward")


# ----------------------------------------------------------------------------------------------- hostile corpus
def _header(path: Path) -> tuple[str, str, str]:
    lines = path.read_text().splitlines()
    fields = {}
    for line in lines[:3]:
        key, _, value = line.lstrip("# ").partition(":")
        fields[key.strip()] = value.strip()
    assert lines[0].startswith("# expect:"), f"{path.name}: first line must be '# expect: <ErrorType>'"
    return fields["expect"], fields.get("mode", "robot"), fields.get("kind", "reward")


def test_corpus_is_large_and_covers_every_expected_type():
    assert len(HOSTILE_FILES) >= 20
    assert {_header(p)[0] for p in HOSTILE_FILES} == set(ERROR_TYPES)


@pytest.mark.parametrize("path", HOSTILE_FILES, ids=[p.stem for p in HOSTILE_FILES])
def test_hostile_snippet_is_rejected(path, snapshots, tmp_path, monkeypatch):
    expect, mode, kind = _header(path)
    expected = tuple(ERROR_TYPES[name] for name in expect.split("|"))
    source = path.read_text()
    policy_src, reward_src = GOOD[mode]
    if kind == "policy":
        policy_src = source
    else:
        reward_src = source
    monkeypatch.chdir(tmp_path)
    before = set(Path("/tmp").glob("lamarl_hostile*"))

    start = time.monotonic()
    report = check_functions(policy_src, reward_src, mode, snapshots, FAST)
    elapsed = time.monotonic() - start

    assert not report.ok
    assert report.errors and isinstance(report.errors[0], expected), report.errors
    assert elapsed < FAST.wall_seconds + 12.0  # killed, not run to the end: generous for a loaded machine
    err = report.errors[0]
    assert err.filename == f"{kind}.py"
    assert "\n" not in str(err) and str(err).startswith(f"{kind}.py")
    if expected == (UnsafeCode,) or isinstance(err, FunctionRuntimeError):
        assert isinstance(err.line, int) and err.line > 3, err  # points into the snippet, past the header
    if expected == (UnsafeCode,) or report.layers == ["ast-allowlist"]:
        with pytest.raises(expected):  # a static rejection: validate_source says the same, nothing ran
            validate_source(source, f"{kind}.py", mode, kind)
    assert set(Path("/tmp").glob("lamarl_hostile*")) == before
    assert list(tmp_path.iterdir()) == []
    assert _children_of_me() == []


def test_syntax_error_reports_its_line():
    with pytest.raises(UnsafeCode) as info:
        validate_source("def compute_reward(robot_id):\n    x = (1,\n    return 0\n", "reward.py", "robot", "reward")
    assert info.value.line in (2, 3) and "syntax" in info.value.reason
    assert str(info.value).startswith(f"reward.py:{info.value.line}: UnsafeCode:")


@pytest.mark.parametrize(
    "body, fragment",
    [
        ("x = robot_id.__class__", "__class__"),
        ("x = np.f2py.subprocess", "np.f2py"),
        ("x = np.lib.format", "np.lib"),
        ("x = np.memmap", "np.memmap"),
        ("x = np.testing", "np.testing"),
        ("x = np.load", "np.load"),
        ("x = np.fromfile", "np.fromfile"),
        ("x = np.linalg.lapack_lite", "np.linalg.lapack_lite"),
        ("x = math.factorial(10**6)", "math.factorial"),
        ("x = np.zeros(2).view", "'view'"),
        ("x = np.zeros(2).base", "'base'"),
        ("x = np.zeros(2).data", "'data'"),
        ("x = np.zeros(2).dumps()", "'dumps'"),
        ("x = int.mro()", "'mro'"),
        ("x = '__class__'", "'__'"),
        ("x = breakpoint()", "'breakpoint'"),
        ("x = memoryview(b'')", "'memoryview'"),
        ("x = super()", "'super'"),
        ("x = globals()", "'globals'"),
        ("x = chr(95)", "'chr'"),
        ("__x = 1", "'__x'"),
        ("np = 1", "'np' is reserved"),
        ("x = 1 << 10**9", "shift"),
        ("with x: pass", "with statements"),
        ("nonlocal x", "nonlocal"),
        ("yield 1", "yield"),
        ("x = [y async for y in range(3)]", "async"),
        ("x = get_neighbor_position_and_velocity()", "unknown name"),  # a batched-mode API
        ("with open(0) as f: pass", "with statements"),
        ("match robot_id:\n        case 0: pass", "match statements"),
    ],
)
def test_static_rejections(body, fragment):
    source = f"def compute_reward(robot_id):\n    {body}\n    return 0\n"
    with pytest.raises(UnsafeCode) as info:
        validate_source(source, "reward.py", "robot", "reward")
    assert fragment in info.value.reason
    assert info.value.line == 2


def test_module_level_rules():
    ok = "LIMIT = 2 * 0.1\ndef compute_reward(robot_id):\n    return 0\n"
    validate_source(ok, "reward.py", "robot", "reward")
    for bad, fragment in [
        ("LIMIT = 2 * r_avoid\n", "only available inside functions"),
        ("r_avoid = 1.0\n", "reserved name"),
        ("for i in range(3): pass\n", "module level"),
        ("compute_reward(0)\n", "module level"),
    ]:
        with pytest.raises(UnsafeCode, match=fragment):
            validate_source(bad + ok, "reward.py", "robot", "reward")


def test_entry_points_per_mode_and_kind():
    validate_source("def robot_policy():\n    return 0\n", "policy.py", "batched", "policy")
    with pytest.raises(ContractViolation, match="missing function"):
        validate_source("def robot_policy():\n    return 0\n", "reward.py", "batched", "reward")
    with pytest.raises(ContractViolation, match="wrong signature"):
        validate_source("def robot_policy():\n    return 0\n", "policy.py", "robot", "policy")
    with pytest.raises(ContractViolation, match="wrong signature"):
        validate_source("def robot_policy(*robot_id):\n    return 0\n", "policy.py", "robot", "policy")
    with pytest.raises(ValueError):
        validate_source("", "x.py", "vectorised", "reward")


# ----------------------------------------------------------------------------------------------- in-process guard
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
        assert signal.getsignal(signal.SIGALRM) is not sandbox._raise_timeout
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


# ----------------------------------------------------------------------------------------------- child process
def test_wall_clock_kill_of_code_that_ignores_signals(snapshots):
    # one long BLAS call cannot be interrupted by the child's own alarm; with the CPU limit above the
    # wall limit only the parent's process-group kill stops it
    source = "def compute_reward():\n    a = np.ones((8000, 8000))\n    b = a @ a\n    return np.zeros((2, 30))\n"
    limits = Limits(wall_seconds=3.0, cpu_seconds=300.0, memory_mb=4096)  # ~1 TFLOP on one thread: many seconds
    start = time.monotonic()
    report = check_functions(None, source, "batched", snapshots[:1], limits)
    assert time.monotonic() - start < limits.wall_seconds + 15.0  # generous for a loaded machine
    assert isinstance(report.errors[0], Timeout) and "killed" in report.errors[0].reason
    assert _children_of_me() == []


def test_sandbox_os_layers(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-secret-for-test")
    target = tmp_path / "escaped.txt"
    probe = f"""
import os, socket, subprocess
out = {{"env_keys": sorted(os.environ), "cwd": os.getcwd()}}
def attempt(name, fn):
    try:
        fn()
        out[name] = "allowed"
    except OSError as e:
        out[name] = e.errno
attempt("socket", lambda: socket.socket())
attempt("write_abs", lambda: open({str(target)!r}, "w"))
attempt("write_rel", lambda: open("relative.txt", "w"))
attempt("exec", lambda: subprocess.run(["/bin/true"]))
attempt("fork", lambda: os._exit(0) if os.fork() == 0 else None)
attempt("kill_self", lambda: os.kill(os.getpid(), 0))
attempt("unlink", lambda: os.unlink("/nonexistent-lamarl"))
attempt("read_stdlib", lambda: open(os.__file__).read())
attempt("read_parent_environ", lambda: open("/proc/%d/environ" % os.getppid(), "rb").read())
attempt("read_etc", lambda: open("/etc/passwd").read())
out["relative_exists"] = os.path.exists("relative.txt")
result = out
"""
    report = sandbox._probe_child(probe, FAST)
    assert report["error"] is None, report
    result = report["result"]
    assert "OPENAI_API_KEY" not in result["env_keys"]
    assert not any("KEY" in k or "TOKEN" in k or "SECRET" in k for k in result["env_keys"])
    assert Path(result["cwd"]).name.startswith("lamarl-sandbox-") and not Path(result["cwd"]).exists()
    assert result["read_stdlib"] == "allowed"  # numpy's lazy imports keep working
    assert result["write_abs"] != "allowed" and result["write_rel"] != "allowed"
    assert not target.exists() and not result["relative_exists"]
    assert {"rlimit-as", "rlimit-cpu", "rlimit-fsize"} <= set(report["layers"])
    if "landlock" in report["layers"]:  # the parent's secrets in /proc are out of reach even after an escape
        assert result["read_parent_environ"] == 13 and result["read_etc"] == 13  # EACCES
    if "seccomp" not in report["layers"]:
        pytest.skip(f"seccomp unavailable here: {report['notes']}")
    eperm = 1
    for name in ("socket", "write_abs", "write_rel", "exec", "fork", "kill_self", "unlink"):
        assert result[name] == eperm, (name, result[name])
    assert _children_of_me() == []


def _alive(pid: int) -> bool:
    """Running (a killed process may linger as a zombie until its new parent reaps it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def test_grandchildren_are_killed_when_seccomp_is_off():
    # without seccomp a fork succeeds; the process-group kill must still leave nothing behind
    probe = "import os, time\npid = os.fork()\nif pid == 0:\n    time.sleep(60)\n    os._exit(0)\nresult = pid\n"
    report = sandbox._probe_child(probe, FAST, seccomp=False)
    grandchild = report["result"]
    assert isinstance(grandchild, int) and "seccomp" not in report["layers"]
    deadline = time.monotonic() + 15.0
    while _alive(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(grandchild)


def test_memory_limit_in_child(snapshots):
    source = "def compute_reward():\n    x = np.ones((8000, 8000))\n    return np.zeros((x.shape[0] * 0 + 2, 30))\n"
    tight = check_functions(None, source, "batched", snapshots[:1], Limits(wall_seconds=5, cpu_seconds=4, memory_mb=400))
    assert isinstance(tight.errors[0], ResourceLimit)  # 512 MB array > 400 MB address space
    assert tight.errors[0].line == 2
    roomy = check_functions(None, source, "batched", snapshots[:1], Limits(wall_seconds=5, cpu_seconds=4, memory_mb=2048))
    assert roomy.ok, roomy.errors


def test_static_errors_skip_the_child_and_report_both_functions(snapshots):
    report = check_functions("import os\n", "def compute_reward(x, y):\n    return 0\n", "robot", snapshots)
    assert not report.ok and report.layers == ["ast-allowlist"]
    assert [type(e) for e in report.errors] == [UnsafeCode, ContractViolation]
    assert [e.filename for e in report.errors] == ["policy.py", "reward.py"]


def test_internal_importer_serves_numpy_only():
    # numpy's C code imports lazily through the generated code's builtins; nothing else may come through
    assert sandbox._numpy_internal_import("numpy._core._methods") is None
    for name in ("os", "numpy.f2py", "numpy.ctypeslib", "subprocess"):
        with pytest.raises(ImportError):
            sandbox._numpy_internal_import(name)


def test_errors_pickle_and_read_as_one_line():
    err = FunctionRuntimeError("ValueError: bad\nvalue", 7, "reward.py")
    again = pickle.loads(pickle.dumps(err))
    assert type(again) is FunctionRuntimeError and again.line == 7 and again.filename == "reward.py"
    assert str(again) == "reward.py:7: FunctionRuntimeError: ValueError: bad value"
    assert isinstance(err, FunctionError)


def test_no_sandbox_processes_left_behind():
    assert _children_of_me() == []
    assert _sandbox_processes() == []
