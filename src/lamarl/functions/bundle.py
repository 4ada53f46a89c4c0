"""Function bundles: a prior policy and a sparse reward, with metadata and provenance, on disk.

A bundle is a directory::

    policy.py     robot_policy(...)   (optional: a reward-only bundle has no prior, e.g. ``mdr``)
    reward.py     compute_reward(...)
    bundle.json   task, mode ("robot" | "batched"), basic skills, key sub-goals, provenance

Loading validates the code (static checks, then a run on sampled simulator states in a locked-down
child process) and returns a :class:`FunctionBundle` whose ``prior_action(task)`` and ``reward(task)``
give ``[n_envs, n_robots, 2]`` and ``[n_envs, n_robots]`` torch tensors each step (in-process, guarded).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from lamarl.errors import LamarlError, validation_message
from lamarl.functions.api import MODES, Mode, Snapshot, snapshot_from_task
from lamarl.functions.safety import CheckReport, CompiledFunctions, Limits, check_functions, compile_functions

BUNDLED_DIR = Path(__file__).parent / "bundles"


class BundleError(LamarlError):
    """A bundle is missing, malformed or fails validation."""


class BundleMeta(BaseModel):
    """``bundle.json``: what the functions are for and where they come from."""

    model_config = ConfigDict(extra="forbid")

    task: str = "assembly"
    mode: Mode = "batched"
    basic_skills: list[str] = Field(default_factory=list)
    key_sub_goals: list[str] = Field(default_factory=list)
    provenance: dict = Field(default_factory=dict)


def bundled_names() -> list[str]:
    """Bundles shipped with the package (run offline)."""
    return sorted(p.name for p in BUNDLED_DIR.iterdir() if (p / "bundle.json").is_file())


def resolve_bundle(name_or_path: str | Path) -> Path:
    """A bundled name (``paper``, ``mdr``, ...) or a directory path -> the bundle directory."""
    path = Path(name_or_path)
    if str(name_or_path) and path.is_dir():  # "" names no bundle, not the working directory
        return path
    if str(name_or_path) in bundled_names():
        return BUNDLED_DIR / str(name_or_path)
    raise BundleError(
        f"no function bundle {str(name_or_path)!r}: not a directory and not one of the bundled {bundled_names()}"
    )


def read_meta(directory: Path) -> BundleMeta:
    meta_path = directory / "bundle.json"
    if not meta_path.is_file():
        raise BundleError(f"bundle {str(directory)!r} has no bundle.json")
    try:
        return BundleMeta.model_validate(json.loads(meta_path.read_text()))
    except json.JSONDecodeError as exc:
        raise BundleError(f"{meta_path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except ValidationError as exc:
        raise BundleError(f"{meta_path}: invalid field {validation_message(exc)}") from None


def read_sources(directory: Path) -> tuple[str | None, str]:
    reward_path, policy_path = directory / "reward.py", directory / "policy.py"
    if not reward_path.is_file():
        raise BundleError(f"bundle {str(directory)!r} has no reward.py")
    policy = policy_path.read_text() if policy_path.is_file() else None
    return policy, reward_path.read_text()


def write_bundle(
    directory: str | Path, *, policy_source: str | None, reward_source: str, meta: BundleMeta | dict
) -> Path:
    """Write a bundle directory (created if needed; existing files are replaced)."""
    directory = Path(directory)
    meta = meta if isinstance(meta, BundleMeta) else BundleMeta.model_validate(meta)
    meta.provenance.setdefault("created", datetime.now(UTC).isoformat(timespec="seconds"))
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "reward.py").write_text(reward_source)
    if policy_source is not None:
        (directory / "policy.py").write_text(policy_source)
    elif (directory / "policy.py").exists():
        (directory / "policy.py").unlink()
    (directory / "bundle.json").write_text(json.dumps(meta.model_dump(), indent=2) + "\n")
    return directory


def copy_bundle(source: str | Path, destination: str | Path) -> Path:
    """``lamarl functions new DIR --from paper``: copy a bundle to edit it."""
    src = resolve_bundle(source)
    dst = Path(destination)
    if dst.exists() and any(dst.iterdir()):
        raise BundleError(f"{str(dst)!r} exists and is not empty; choose a new directory")
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("policy.py", "reward.py", "bundle.json"):
        if (src / name).is_file():
            shutil.copy2(src / name, dst / name)
    meta = read_meta(dst)
    meta.provenance = {**meta.provenance, "copied_from": str(source), "author": "user (edited copy)"}
    (dst / "bundle.json").write_text(json.dumps(meta.model_dump(), indent=2) + "\n")
    return dst


def sample_snapshots(n_states: int = 16, seed: int = 0, config=None) -> list[Snapshot]:
    """Validation states: reset states (robots mostly outside the shape) and Mean-shift rollout states
    (robots inside, neighbours close), two batches of ``n_states // 2`` envs each."""
    from lamarl.controllers.meanshift import MeanShiftController
    from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

    half = max(1, n_states // 2)
    task = AssemblyTask(config or AssemblyConfig(), n_envs=half)
    task.reset(seed=seed)
    snapshots = [snapshot_from_task(task)]
    controller = MeanShiftController()
    with torch.no_grad():
        for _ in range(60):
            task.step(controller(task))
    snapshots.append(snapshot_from_task(task))
    return snapshots


@dataclass
class BundleCheck:
    """Verdict of ``lamarl functions check``."""

    ok: bool
    path: str
    mode: str
    reasons: list[str] = field(default_factory=list)
    layers: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "ok": self.ok,
            "path": self.path,
            "mode": self.mode,
            "reasons": self.reasons,
            "layers": self.layers,
            "stats": self.stats,
        }


def check_bundle(
    name_or_path: str | Path, *, n_states: int = 8, seed: int = 0, limits: Limits | None = None, config=None
) -> BundleCheck:
    """Static checks plus a sandboxed run on sampled states; never raises for bad code, reports instead."""
    try:
        directory = resolve_bundle(name_or_path)
        meta = read_meta(directory)
        policy, reward = read_sources(directory)
    except BundleError as exc:
        return BundleCheck(ok=False, path=str(name_or_path), mode="?", reasons=[str(exc)])
    report: CheckReport = check_functions(
        policy, reward, meta.mode, lambda: sample_snapshots(n_states, seed, config), limits or Limits()
    )
    reasons = [str(e) for e in report.errors]
    if report.ok and policy is None:
        reasons = ["no policy.py: reward-only bundle (no prior)"]
    return BundleCheck(
        ok=report.ok,
        path=str(directory),
        mode=meta.mode,
        reasons=reasons,
        layers=list(report.layers),
        stats={"policy": report.policy_stats, "reward": report.reward_stats},
    )


class FunctionBundle:
    """A validated bundle, ready to give prior actions and rewards for a task each step."""

    def __init__(self, directory: Path, meta: BundleMeta, compiled: CompiledFunctions, check: BundleCheck | None):
        self.path = directory
        self.meta = meta
        self.compiled = compiled
        self.check = check

    @property
    def has_prior(self) -> bool:
        return self.compiled.has_policy

    def prior_action(self, task) -> torch.Tensor:
        """``[n_envs, n_robots, 2]`` prior action for the task's current state, in [-1, 1]."""
        if not self.has_prior:
            raise BundleError(f"bundle {str(self.path)!r} has no prior policy (policy.py)")
        out = self.compiled.policy(snapshot_from_task(task))
        return torch.as_tensor(np.asarray(out), dtype=torch.float32, device=task.device)

    def reward(self, task) -> torch.Tensor:
        """``[n_envs, n_robots]`` sparse reward (0/1) of the task's current state."""
        out = self.compiled.reward(snapshot_from_task(task))
        return torch.as_tensor(np.asarray(out), dtype=torch.float32, device=task.device)

    def describe(self) -> str:
        return f"{self.path.name} ({self.meta.mode}, {'prior + reward' if self.has_prior else 'reward only'})"


def load_bundle(name_or_path: str | Path, *, validate: bool = True, limits: Limits | None = None) -> FunctionBundle:
    """Load a bundle; with ``validate`` (default) it must pass :func:`check_bundle` first."""
    directory = resolve_bundle(name_or_path)
    meta = read_meta(directory)
    if meta.mode not in MODES:
        raise BundleError(f"bundle {str(directory)!r}: unknown mode {meta.mode!r}")
    policy, reward = read_sources(directory)
    check = None
    if validate:
        check = check_bundle(directory, limits=limits)
        if not check.ok:
            raise BundleError(f"bundle {str(directory)!r} failed validation: " + "; ".join(check.reasons))
    compiled = compile_functions(policy, reward, meta.mode)
    return FunctionBundle(directory, meta, compiled, check)
