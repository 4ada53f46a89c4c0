"""``check_functions``: static validation, then every function on every snapshot in the sandboxed child.

A pipeline of small steps over one :class:`_Check`. The parent trusts nothing the child sends: each record
is parsed defensively, each array must meet the output contract, each function's two passes must agree
(the second ran the robots in reverse order), and a child that ended early is blamed on the function it
was running.
"""

from __future__ import annotations

import json
import logging
import math
import signal
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lamarl.functions.api import Snapshot
from lamarl.functions.safety.child import ChildRun, run_child
from lamarl.functions.safety.errors import (
    ERROR_TYPES,
    ContractViolation,
    FunctionError,
    FunctionRuntimeError,
    Limits,
    ResourceLimit,
    SandboxUnavailable,
    Timeout,
)
from lamarl.functions.safety.inprocess import check_values
from lamarl.functions.safety.static import KIND_ENTRY, validated

log = logging.getLogger(__name__)


@dataclass
class CheckReport:
    """Outcome of :func:`check_functions`. ``layers``: the protection layers that were active."""

    ok: bool
    errors: list[FunctionError]
    layers: list[str]
    policy_stats: dict = field(default_factory=dict)
    reward_stats: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


_HOST_LAYERS = [
    "ast-allowlist",
    "minimal-namespace",
    "child-process",
    "isolated-interpreter",
    "no-env-secrets",
    "tmp-cwd",
    "wall-kill",
    "output-cap",
]
_EXPECTED_SHAPE = {"policy": lambda s: (s.n_envs, s.n_robots, 2), "reward": lambda s: (s.n_envs, s.n_robots)}


def check_functions(
    policy_source: str | None,
    reward_source: str,
    mode: str,
    snapshots: list[Snapshot] | Callable[[], list[Snapshot]],
    limits: Limits = Limits(),
    *,
    policy_filename: str = "policy.py",
    reward_filename: str = "reward.py",
) -> CheckReport:
    """Static validation, then every function on every snapshot (twice, for determinism) in a sandboxed child.

    ``snapshots`` may be a function that samples them: it is called only once the static layer has passed, so
    that code the AST rules refuse costs no simulation. A static failure reports every source's static error
    and starts no child.

    Never raises for bad generated code: each problem is a typed :class:`FunctionError` in ``errors`` (at
    most one per function). Returns within about ``limits.wall_seconds`` + 1 s whatever the code does.
    Raises :class:`SandboxUnavailable` only when the sandbox interpreter itself cannot run.
    """
    sources = {"reward": (reward_source, reward_filename)}
    if policy_source is not None:
        sources = {"policy": (policy_source, policy_filename), **sources}
    def_lines, errors = _validate(sources, mode)
    if errors:
        return CheckReport(False, errors, ["ast-allowlist"])
    check = _Check(sources, mode, list(snapshots() if callable(snapshots) else snapshots), limits, def_lines)
    run = run_child({"mode": mode, "sources": sources, "snapshots": check.snapshots}, limits, check.output_cap())
    layers, notes, records, running = check.read(run)
    check.collect(records)
    check.blame_early_end(run, running)
    check.compare_passes()
    return check.report(layers, notes, records)


def _validate(sources: dict[str, tuple[str, str]], mode: str) -> tuple[dict[str, int], list[FunctionError]]:
    """Every source's entry-point line, or its static error: all are reported, and nothing runs if any."""
    def_lines: dict[str, int] = {}
    errors: list[FunctionError] = []
    for kind, (source, filename) in sources.items():
        try:
            def_lines[kind] = validated(source, filename, mode, kind)[1]
        except FunctionError as e:
            errors.append(e)
    return def_lines, errors


@dataclass
class _Check:
    """One sandboxed check: its inputs and what the steps have found so far (at most one error per kind)."""

    sources: dict[str, tuple[str, str]]  # kind -> (source, filename), the policy first
    mode: str
    snapshots: list[Snapshot]
    limits: Limits
    def_lines: dict[str, int]
    errors: list[FunctionError] = field(default_factory=list)
    failed: set[str] = field(default_factory=set)
    outputs: dict[tuple[str, int, int], np.ndarray] = field(default_factory=dict)  # (kind, pass, snapshot)

    def output_cap(self) -> int:
        """Bytes the child may write: the arrays of both passes and room for the JSON frames."""
        array_bytes = sum(8 * math.prod(_EXPECTED_SHAPE[k](s)) for s in self.snapshots for k in self.sources)
        return 2 * array_bytes + 4096 * (2 * len(self.snapshots) + 1) * len(self.sources) + 65536

    def read(self, run: ChildRun) -> tuple[list[str], list[str], list[dict], str | None]:
        """The child's frames parsed (see :func:`_parse_child_output`); :class:`SandboxUnavailable` when the
        child ended before it reported its layers, on its own (not killed by the parent)."""
        try:
            layers, notes, records, running = _parse_child_output(run.frames)
        except (ValueError, TypeError) as e:
            layers, notes, records, running = [], [], [], None
            reward_file = self.sources["reward"][1]
            self.errors.append(
                FunctionRuntimeError(f"the sandboxed process produced malformed output ({e})", None, reward_file)
            )
        if not any(kind == b"L" for kind, _ in run.frames) and not (run.timed_out or run.output_exceeded):
            raise SandboxUnavailable(
                f"the sandbox process failed before running generated code (exit {run.returncode}): {run.stderr[-2000:]}"
            )
        for note in notes:
            log.info("sandbox: %s", note)
        return layers, notes, records, running

    def collect(self, records: list[dict]) -> None:
        """Each result record becomes a checked output or its function's error (later records then ignored)."""
        for rec in records:
            kind = rec.get("kind")
            if kind in self.sources and kind not in self.failed:
                self._collect_record(kind, rec)

    def _collect_record(self, kind: str, rec: dict) -> None:
        filename = self.sources[kind][1]
        snap = rec.get("snapshot")
        at_state = f" (state {snap})" if isinstance(snap, int) and snap >= 0 else ""
        if rec.get("status") == "error":
            self._fail(kind, _reported_error(rec, self.limits, at_state, filename))
            return
        try:
            p, k = int(rec["pass"]), int(snap)
            shape = _EXPECTED_SHAPE[kind](self.snapshots[k])
            data = rec.get("data", b"")
            if rec.get("shape") != list(shape) or len(data) != 8 * math.prod(shape):
                raise ValueError(f"{len(data)} bytes for shape {rec.get('shape')}, expected {shape}")
            values = np.frombuffer(data, dtype="<f8").reshape(shape).astype(np.float64)
            self.outputs[(kind, p, k)] = check_values(kind, values, line=self.def_lines[kind], filename=filename)
        except FunctionError as e:
            self._fail(kind, type(e)(e.reason + at_state, e.line, e.filename))
        except (KeyError, ValueError, TypeError, IndexError) as e:
            self._fail(
                kind, FunctionRuntimeError(f"the sandboxed process produced malformed output ({e})", None, filename)
            )

    def _fail(self, kind: str, error: FunctionError) -> None:
        self.errors.append(error)
        self.failed.add(kind)

    def _complete(self) -> set[str]:
        """The kinds with an output for both passes over every snapshot."""
        n = len(self.snapshots)
        return {k for k in self.sources if all((k, p, s) in self.outputs for p in (0, 1) for s in range(n))}

    def blame_early_end(self, run: ChildRun, running: str | None) -> None:
        """The process ended early: blame the function that was running (the last "started" frame)."""
        complete = self._complete()
        incomplete = [k for k in self.sources if k not in complete and k not in self.failed]
        if incomplete and not any(isinstance(e, Timeout) for e in self.errors):
            culprit = running if running in incomplete else incomplete[0]
            self._fail(culprit, _abnormal_end(run, self.limits, self.sources[culprit][1]))

    def compare_passes(self) -> None:
        """Determinism: the same state must give the same output in both passes."""
        for kind in sorted(self._complete() - self.failed):
            for k in range(len(self.snapshots)):
                first, second = self.outputs[(kind, 0, k)], self.outputs[(kind, 1, k)]
                if not np.array_equal(first, second):
                    diff = float(np.max(np.abs(first - second)))
                    self._fail(
                        kind,
                        ContractViolation(
                            f"non-deterministic: {KIND_ENTRY[kind]} gave different outputs for the same state {k} "
                            f"(max difference {diff:g}); do not keep state between calls",
                            self.def_lines[kind],
                            self.sources[kind][1],
                        ),
                    )
                    break

    def report(self, layers: list[str], notes: list[str], records: list[dict]) -> CheckReport:
        """The verdict, with statistics of the first pass of every function that passed."""
        first_pass = {
            k: [self.outputs[(k, 0, s)] for s in range(len(self.snapshots))] for k in self._complete() - self.failed
        }
        stats = {k: _stats(k, arrays, self.snapshots, records) for k, arrays in first_pass.items()}
        return CheckReport(
            ok=not self.errors,
            errors=self.errors,
            layers=_HOST_LAYERS + layers,
            policy_stats=stats.get("policy", {}),
            reward_stats=stats.get("reward", {}),
            notes=notes,
        )


def _reported_error(rec: dict, limits: Limits, at_state: str, filename: str) -> FunctionError:
    """The error the child reported, as its type; a timeout names the limits, not the child's budget."""
    cls = ERROR_TYPES.get(rec.get("type"), FunctionRuntimeError)
    line = rec.get("line") if isinstance(rec.get("line"), int) else None
    reason = str(rec.get("reason"))
    if cls is Timeout:
        reason = f"time limit exceeded (wall {limits.wall_seconds:g} s, CPU {limits.cpu_seconds:g} s)"
    return cls(reason + at_state, line, filename)


def _parse_child_output(frames: list[tuple[bytes, bytes]]) -> tuple[list[str], list[str], list[dict], str | None]:
    """(layers, notes, result records with their array bytes, kind running when the output ended)."""
    layers, notes, records = [], [], []
    running = None
    pending: dict | None = None
    for kind, body in frames:
        if kind == b"A":
            if pending is None:
                raise ValueError("array without a record")
            pending["data"], pending = body, None
            continue
        obj = json.loads(body)
        if not isinstance(obj, dict):
            raise ValueError("frame is not an object")
        if kind == b"L":
            layers = [x for x in obj.get("layers", []) if isinstance(x, str)]
            notes = [str(x) for x in obj.get("notes", [])]
        elif kind == b"P":
            running = obj.get("kind") if isinstance(obj.get("kind"), str) else None
        elif kind == b"R":
            records.append(obj)
            pending = obj if obj.get("status") == "ok" else None
            running = None
    return layers, notes, records, running


def _abnormal_end(run: ChildRun, limits: Limits, filename: str) -> FunctionError:
    """Why the child ended without finishing: the parent's kill, a signal (rlimits), or a crash."""
    rc = run.returncode
    if run.output_exceeded:
        return ResourceLimit("output size limit exceeded (process killed)", None, filename)
    if run.timed_out:
        return Timeout(f"wall-clock limit of {limits.wall_seconds:g} s exceeded (process killed)", None, filename)
    if rc is not None and rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        if -rc == signal.SIGXCPU or (-rc == signal.SIGKILL and run.cpu_seconds >= math.ceil(limits.cpu_seconds) - 0.05):
            return Timeout(f"CPU time limit of {limits.cpu_seconds:g} s exceeded (process killed)", None, filename)
        if -rc in (signal.SIGKILL, signal.SIGXFSZ):
            return ResourceLimit(f"process killed by {name} (memory or file-size limit)", None, filename)
        return FunctionRuntimeError(f"the sandboxed process crashed ({name})", None, filename)
    if "MemoryError" in run.stderr:
        return ResourceLimit("out of memory", None, filename)
    tail = run.stderr.strip().splitlines()[-1:] or [f"exit status {rc}"]
    return FunctionRuntimeError(f"the sandboxed process ended early: {tail[0]}", None, filename)


def _stats(kind: str, arrays: list[np.ndarray], snapshots: list[Snapshot], records: list[dict]) -> dict:
    seconds = [r["seconds"] for r in records if r.get("kind") == kind and isinstance(r.get("seconds"), (int, float))]
    out: dict = {"n_states": len(arrays), "n_robot_states": int(sum(a.shape[0] * a.shape[1] for a in arrays))}
    if seconds:
        out["mean_call_seconds"] = float(np.mean(seconds))
    if not arrays:
        return out
    if kind == "reward":
        flat = np.concatenate([a.ravel() for a in arrays])
        inside = np.concatenate([s.in_region.ravel() for s in snapshots]).astype(bool)
        out.update(
            mean_reward=float(flat.mean()),
            fraction_ones=float((flat == 1).mean()),
            ones_outside_region=int(((flat == 1) & ~inside).sum()),
            fraction_ones_inside_region=float(flat[inside].mean()) if inside.any() else 0.0,
            per_state_mean=[float(a.mean()) for a in arrays],
        )
    else:
        flat = np.concatenate([a.reshape(-1, 2) for a in arrays])
        norm = np.linalg.norm(flat, axis=1)
        out.update(
            mean_abs_action=float(np.abs(flat).mean()),
            mean_action_norm=float(norm.mean()),
            fraction_saturated=float((np.abs(flat) >= 1.0).mean()),
            fraction_zero=float((norm == 0).mean()),
        )
    return out
