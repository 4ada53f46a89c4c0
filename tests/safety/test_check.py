"""``check_functions`` (:mod:`lamarl.functions.safety.check`): good pairs pass, and the hostile corpus fails.

``hostile/*.py``: one attack or broken function per file; the header says what must happen::

    # expect: UnsafeCode      (one of UnsafeCode|Timeout|ResourceLimit|ContractViolation|FunctionRuntimeError)
    # mode: robot             (robot|batched)
    # kind: reward            (reward|policy: which function the snippet replaces in a good pair)
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from safety_cases import FAST, GOOD, ROBOT_REWARD, children_of_me, make_snapshots, sandbox_processes

from lamarl.functions.api import Snapshot
from lamarl.functions.safety import (
    CheckReport,
    ContractViolation,
    FunctionRuntimeError,
    ResourceLimit,
    Timeout,
    UnsafeCode,
    check_functions,
    compile_functions,
    validate_source,
)

HOSTILE_DIR = Path(__file__).parent / "hostile"
HOSTILE_FILES = sorted(HOSTILE_DIR.glob("*.py"))
ERROR_TYPES = {c.__name__: c for c in (UnsafeCode, Timeout, ResourceLimit, ContractViolation, FunctionRuntimeError)}


@pytest.fixture(scope="module")
def snapshots() -> list[Snapshot]:
    return make_snapshots()


@pytest.mark.parametrize("mode", ["robot", "batched"])
def test_good_pair_passes_in_child_and_in_process(mode, snapshots):
    policy_src, reward_src = GOOD[mode]
    report = check_functions(policy_src, reward_src, mode, snapshots)
    assert isinstance(report, CheckReport)
    assert report.ok, report.errors
    for layer in (
        "ast-allowlist",
        "minimal-namespace",
        "child-process",
        "no-env-secrets",
        "wall-kill",
        "rlimit-cpu",
        "rlimit-as",
        "rlimit-fsize",
    ):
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


def test_reward_only_bundle(snapshots):
    fns = compile_functions(None, ROBOT_REWARD, "robot")
    assert not fns.has_policy
    assert fns.reward(snapshots[0]).shape == (2, 30)
    with pytest.raises(ContractViolation):
        fns.policy(snapshots[0])
    report = check_functions(None, ROBOT_REWARD, "robot", snapshots[:1], FAST)
    assert report.ok and report.policy_stats == {} and report.reward_stats["n_states"] == 1


def test_static_errors_skip_the_child_and_report_both_functions(snapshots):
    report = check_functions("import os\n", "def compute_reward(x, y):\n    return 0\n", "robot", snapshots)
    assert not report.ok and report.layers == ["ast-allowlist"]
    assert [type(e) for e in report.errors] == [UnsafeCode, ContractViolation]
    assert [e.filename for e in report.errors] == ["policy.py", "reward.py"]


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
    assert {_header(p)[0].split("|")[0] for p in HOSTILE_FILES} == set(ERROR_TYPES)  # each type first somewhere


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
    assert children_of_me() == []


def test_no_sandbox_processes_left_behind():
    assert children_of_me() == []
    assert sandbox_processes() == []
