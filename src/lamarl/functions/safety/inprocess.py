"""Running validated code in this process: the guarded program, the output contract, and the training loader.

Training calls the functions at every step, so it runs them here (:func:`compile_functions`), protected by
the static layers only, a per-call wall-clock guard (``SIGALRM``, main thread) and the output contract
checks; :func:`~lamarl.functions.safety.check_functions` runs the same :class:`Program` in the sandboxed child
first. Nothing here imports ctypes or subprocess.
"""

from __future__ import annotations

import contextlib
import copy
import math
import signal
import threading
import time
import traceback
import types

import numpy as np

from lamarl.functions.api import Snapshot, api_namespace
from lamarl.functions.safety.errors import (
    ContractViolation,
    FunctionError,
    FunctionRuntimeError,
    Limits,
    ResourceLimit,
    Timeout,
    UnsafeCode,
)
from lamarl.functions.safety.namespace import MATH_FACADE, NP_FACADE, SAFE_BUILTINS
from lamarl.functions.safety.static import AST_LOCK, KIND_ENTRY, validated

_FLOAT64 = np.dtype(np.float64)


class SandboxTimeout(BaseException):
    """Raised by the alarm handler; a BaseException so nothing on the way down swallows it."""


def raise_timeout(signum, frame):
    raise SandboxTimeout()


@contextlib.contextmanager
def _wall_guard(seconds: float | None):
    """Interrupt Python-level code after ``seconds`` (main thread only; C loops are not interrupted)."""
    usable = (
        seconds
        and seconds > 0
        and hasattr(signal, "setitimer")
        and threading.current_thread() is threading.main_thread()
    )
    if not usable:
        yield
        return
    old_handler = signal.signal(signal.SIGALRM, raise_timeout)
    old_delay, old_interval = signal.setitimer(signal.ITIMER_REAL, seconds)
    start = time.monotonic()
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old_handler if old_handler is not None else signal.SIG_DFL)
        if old_delay > 0:  # re-arm whoever had the alarm before us (e.g. pytest-timeout)
            signal.setitimer(signal.ITIMER_REAL, max(old_delay - (time.monotonic() - start), 1e-3), old_interval)


def _generated_line(tb, filename: str) -> int | None:
    line = None
    for frame, lineno in traceback.walk_tb(tb):
        if frame.f_code.co_filename == filename:
            line = lineno
    return line


class Program:
    """One validated source executed into its own minimal globals."""

    def __init__(
        self, source: str, filename: str, mode: str, kind: str, *, wall_seconds: float | None, max_elements: int
    ):
        tree, self.def_line = validated(source, filename, mode, kind)
        self.filename, self.mode, self.kind = filename, mode, kind
        self.wall_seconds, self.max_elements = wall_seconds, max_elements
        try:
            with AST_LOCK:
                code = compile(tree, filename, "exec")
        except (SyntaxError, RecursionError, MemoryError, ValueError) as e:
            raise UnsafeCode(f"cannot compile: {type(e).__name__}: {e}", getattr(e, "lineno", None), filename) from None
        self.globals: dict = {"__builtins__": dict(SAFE_BUILTINS), "np": NP_FACADE, "math": MATH_FACADE}
        self._guarded(lambda: exec(code, self.globals))
        self._own_names = set(self.globals) - {"__builtins__", "np", "math"}
        self.fn = self.globals[KIND_ENTRY[kind]]

    def state(self) -> dict:
        """A deep copy of what generated code could keep between calls: its module-level values and the
        default arguments of its functions (compared before and after a check run)."""
        state = {}
        for name in self._own_names:
            value = self.globals.get(name)
            if isinstance(value, types.FunctionType):
                state[f"{name} defaults"] = (value.__defaults__, value.__kwdefaults__)
            else:
                state[name] = value
        try:
            return copy.deepcopy(state)
        except Exception:  # e.g. a module-level generator: not comparable, not checked
            return {}

    def _guarded(self, call):
        try:
            with _wall_guard(self.wall_seconds), np.errstate(all="ignore"):
                return call()
        except SandboxTimeout as e:
            limit = f"wall-clock limit of {self.wall_seconds:g} s" if self.wall_seconds else "time limit"
            raise Timeout(f"{limit} exceeded", _generated_line(e.__traceback__, self.filename), self.filename) from None
        except FunctionError as e:
            if e.filename is None:
                e.filename = self.filename
            raise
        except MemoryError as e:
            raise ResourceLimit(
                f"out of memory: {e}" if str(e) else "out of memory",
                _generated_line(e.__traceback__, self.filename),
                self.filename,
            ) from None
        except Exception as e:
            line = _generated_line(e.__traceback__, self.filename)
            raise FunctionRuntimeError(f"{type(e).__name__}: {e}", line, self.filename) from None

    def raw(self, snapshot: Snapshot, *, reverse: bool = False) -> np.ndarray:
        """Outputs for every robot as float64 ``[E, N, 2]`` (policy) or ``[E, N]`` (reward), unchecked values."""
        return self._guarded(lambda: self._run(snapshot, reverse))

    def _run(self, snapshot: Snapshot, reverse: bool) -> np.ndarray:
        n_envs, n_robots = snapshot.n_envs, snapshot.n_robots
        tail = (2,) if self.kind == "policy" else ()
        namespace, api = api_namespace(snapshot, self.mode, kind=self.kind)
        self.globals.update(namespace)
        fn = self.fn
        if self.mode == "batched":
            return self._as_output(fn(), (n_envs, n_robots, *tail), "")
        out = np.empty((n_envs, n_robots, *tail))
        envs = range(n_envs - 1, -1, -1) if reverse else range(n_envs)
        robots = range(n_robots - 1, -1, -1) if reverse else range(n_robots)
        plain = self._plain_output
        for e in envs:
            api.bind(e)
            self.globals["l_cell"] = float(snapshot.l_cell[e])
            out_e = out[e]
            for i in robots:
                value = fn(i)
                out_e[i] = value if plain(value) else self._as_output(value, tail, f" for env {e}, robot {i}")
        return out

    def _plain_output(self, value) -> bool:
        """Whether one robot's output is already what :meth:`_as_output` would make of it (a float64 array of
        shape (2,) from a policy, 0 or 1 from a reward), so the per-robot loop can store it as it is."""
        if self.kind == "reward":
            return type(value) in (int, bool, float) and (value == 0 or value == 1)
        return type(value) is np.ndarray and value.dtype is _FLOAT64 and value.shape == (2,) and self.max_elements >= 2

    def _as_output(self, value, shape: tuple, where: str) -> np.ndarray:
        name = KIND_ENTRY[self.kind]
        try:
            arr = np.asarray(value)
        except MemoryError:
            raise
        except Exception as e:
            raise ContractViolation(
                f"{name} returned {type(value).__name__} that is not an array ({e})", self.def_line, self.filename
            ) from None
        if arr.size > self.max_elements:
            raise ResourceLimit(
                f"{name} returned {arr.size} elements (limit {self.max_elements})", self.def_line, self.filename
            )
        if arr.dtype.kind not in "biuf":
            raise ContractViolation(
                f"{name} returned dtype {arr.dtype}{where}; expected numbers (float or bool)",
                self.def_line,
                self.filename,
            )
        if self.mode == "robot" and self.kind == "reward" and arr.shape == (1,):
            arr = arr.reshape(())
        if arr.shape != shape:
            raise ContractViolation(
                f"{name} returned shape {arr.shape}{where}, expected {shape}", self.def_line, self.filename
            )
        return arr.astype(np.float64)


def _same_state(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same_state(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same_state(a[k], b[k]) for k in a)
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    try:
        return bool(a == b)
    except Exception:
        return False


def changed_state(before: dict, after: dict) -> str | None:
    """Name of the first module-level value or default argument that changed, if any."""
    for name in sorted(set(before) | set(after)):
        if name not in before or name not in after or not _same_state(before[name], after[name]):
            return name
    return None


def check_values(kind: str, values: np.ndarray, *, line: int | None, filename: str) -> np.ndarray:
    """Finite, reward in {0, 1}; the policy is clipped to [-1, 1]. Shared by the in-process and sandbox paths."""
    name = KIND_ENTRY[kind]
    finite = np.isfinite(values)
    if not finite.all():
        idx = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ContractViolation(f"{name} returned {values[idx]} (NaN or inf) at index {idx}", line, filename)
    if kind == "reward":
        binary = (values == 0) | (values == 1)
        if not binary.all():
            idx = tuple(int(i) for i in np.argwhere(~binary)[0])
            raise ContractViolation(f"{name} must return 0 or 1, got {values[idx]:g} at index {idx}", line, filename)
        return values
    return np.clip(values, -1.0, 1.0)


class CompiledFunctions:
    """Validated generated functions executed in a minimal namespace in-process (for training speed).

    ``policy``/``reward`` evaluate every robot of every env of a :class:`Snapshot`; each call is guarded:
    exceptions become :class:`FunctionRuntimeError` with the generated line, bad outputs
    :class:`ContractViolation`, a call running past ``wall_seconds`` :class:`Timeout` (main thread only).
    """

    layers = ("ast-allowlist", "minimal-namespace", "call-wall-guard", "output-contract")

    def __init__(self, policy: Program | None, reward: Program, mode: str) -> None:
        self.mode = mode
        self._policy = policy
        self._reward = reward

    @property
    def has_policy(self) -> bool:
        return self._policy is not None

    def policy(self, snapshot: Snapshot) -> np.ndarray:
        """Prior actions ``[E, N, 2]`` float64 clipped to [-1, 1]."""
        if self._policy is None:
            raise ContractViolation("this bundle has no prior policy (reward only)")
        p = self._policy
        return check_values("policy", p.raw(snapshot), line=p.def_line, filename=p.filename)

    def reward(self, snapshot: Snapshot) -> np.ndarray:
        """Sparse rewards ``[E, N]`` float64 with values in {0, 1}."""
        r = self._reward
        return check_values("reward", r.raw(snapshot), line=r.def_line, filename=r.filename)


def compile_functions(
    policy_source: str | None,
    reward_source: str,
    mode: str,
    *,
    policy_filename: str = "policy.py",
    reward_filename: str = "reward.py",
    wall_seconds: float | None = Limits().wall_seconds,
    max_output_elements: int = Limits().max_output_elements,
) -> CompiledFunctions:
    """Validate and load generated functions in-process (``policy_source=None``: a reward-only bundle).

    Run :func:`check_functions` first: in-process execution has no OS-level limits.
    """
    opts = dict(wall_seconds=wall_seconds, max_elements=max_output_elements)
    reward = Program(reward_source, reward_filename, mode, "reward", **opts)
    policy = None if policy_source is None else Program(policy_source, policy_filename, mode, "policy", **opts)
    return CompiledFunctions(policy, reward, mode)
