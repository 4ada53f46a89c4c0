"""The safe loader for LLM-generated functions (prior policy ``robot_policy`` and sparse reward ``compute_reward``).

Generated code is untrusted input. It is accepted only after layered checks
(the design and its reasons: docs/sandbox.md):

1. **AST allow-list** (:func:`validate_source`): allowed node types only; no imports, classes, decorators,
   ``try``/``with``/``match``/``global``/``async``; no name or string containing ``__``; attribute names from an
   explicit allow-list (curated numpy/math names and harmless value methods, so no ``gi_frame``, ``ctypes``,
   ``tofile``, ``format`` ...); every loaded name must be bound in the code, an API name or a safe builtin.
   Precise, line-numbered errors feed the LLM repair loop.
2. **Minimal namespace**: the basic APIs of :mod:`lamarl.functions.api`, the constants, safe builtins and
   *facades* named ``np``/``math`` that expose an explicit list of numeric functions (never the modules:
   ``np.f2py.subprocess`` and ``np.ctypeslib.ctypes`` reach the OS without a single underscore).
3. **Child process** (:func:`check_functions`): a fresh ``python -I`` interpreter with a scrubbed environment,
   a fresh temp dir as working directory, ``RLIMIT_CPU``/``RLIMIT_AS``/``RLIMIT_FSIZE=0``/``RLIMIT_CORE=0``,
   a wall-clock kill of its whole process group, capped output read in a safe binary format (never pickle),
   a Landlock ruleset (reads only beneath the interpreter's own directories: no ``/proc/<parent>``, no
   home, no ``/etc``; no writes) and a seccomp-bpf filter (Linux x86_64/aarch64, installed with ctypes)
   that makes process creation, exec, sockets, signals, file creation/modification and ``open`` for
   writing fail with ``EPERM``. Both are optional: when one cannot be installed it is left out of
   :attr:`CheckReport.layers` and logged. The parent checks every returned array (shape, finite, reward in
   {0, 1}), runs each function twice per state (robots in reverse order the second time) for determinism,
   and compares module-level state and default arguments before and after (hidden counters, caches).

Layers 1-2 are defence in depth and feedback; layer 3 is the security boundary. Training runs validated
code in-process (:func:`compile_functions`) for speed, protected by layers 1-2 only, with a per-call
wall-clock guard (``SIGALRM``, main thread) and the same output contract checks: run
:func:`check_functions` on a candidate first.
"""

from __future__ import annotations

import ast
import contextlib
import copy
import ctypes
import importlib
import json
import logging
import math
import os
import platform
import selectors
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import types
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lamarl.errors import LamarlError
from lamarl.functions.api import CONSTANTS_DOC, ENTRY_POINTS, MODES, Snapshot, api_names, api_namespace

log = logging.getLogger(__name__)

KIND_ENTRY = {"policy": "robot_policy", "reward": "compute_reward"}
#: held while this module converts source <-> AST (``ast.parse``, ``compile(tree)``): CPython 3.11 can fail
#: when threads build ASTs at once (python/cpython#106905). Other modules parsing code may share it.
AST_LOCK = threading.RLock()
MAX_SOURCE_CHARS = 200_000
MAX_REASON_CHARS = 600


# ----------------------------------------------------------------------------------------------- errors
class FunctionError(LamarlError):
    """A generated function was rejected; ``str()`` is one line ``file:line: Kind: reason``."""

    def __init__(self, reason: str, line: int | None = None, filename: str | None = None) -> None:
        text = " ".join(str(reason).split())
        self.reason = text if len(text) <= MAX_REASON_CHARS else text[: MAX_REASON_CHARS - 3] + "..."
        self.line = line
        self.filename = filename
        super().__init__(self.reason)

    def __str__(self) -> str:
        where = self.filename or "<generated>"
        if self.line is not None:
            where += f":{self.line}"
        return f"{where}: {type(self).__name__}: {self.reason}"

    def __reduce__(self):
        return type(self), (self.reason, self.line, self.filename)


class UnsafeCode(FunctionError):
    """Rejected by static analysis (syntax error, disallowed construct, name or attribute)."""


class ContractViolation(FunctionError):
    """Wrong entry point or signature, or an output of the wrong shape/dtype, non-finite, reward not in
    {0, 1}, or non-deterministic."""


class Timeout(FunctionError):
    """Wall-clock or CPU time limit exceeded."""


class ResourceLimit(FunctionError):
    """Memory, output-size or file-size limit exceeded."""


class FunctionRuntimeError(FunctionError):
    """An exception raised inside the generated code (``line`` is the generated line)."""


class SandboxUnavailable(LamarlError):
    """The sandbox process itself could not start (an installation problem, not the generated code's fault)."""


ERROR_TYPES = {c.__name__: c for c in (UnsafeCode, ContractViolation, Timeout, ResourceLimit, FunctionRuntimeError)}


@dataclass(frozen=True)
class Limits:
    """Limits of one :func:`check_functions` run (seconds, MiB of address space, output elements)."""

    wall_seconds: float = 10.0
    cpu_seconds: float = 8.0
    memory_mb: int = 1024
    max_output_elements: int = 10_000_000


# ----------------------------------------------------------------------------------------------- facades
NUMPY_NAMES = tuple(
    """array asarray copy zeros zeros_like ones ones_like full full_like arange linspace eye identity where
    clip sqrt square cbrt exp log log1p log2 log10 abs absolute fabs sum mean median std var prod min max amin
    amax minimum maximum fmin fmax argmin argmax argsort sort partition argpartition dot matmul inner outer
    einsum stack vstack hstack column_stack concatenate expand_dims squeeze reshape transpose swapaxes moveaxis
    broadcast_to broadcast_arrays tile repeat any all isfinite isnan isinf nan_to_num pi e inf nan float64
    float32 int64 int32 bool_ cos sin tan arccos arcsin arctan arctan2 sinh cosh tanh hypot sign copysign round
    around floor ceil trunc cumsum cumprod diff take take_along_axis put_along_axis count_nonzero nonzero
    flatnonzero argwhere unique logical_and logical_or logical_not logical_xor newaxis power divide true_divide
    multiply add subtract mod remainder floor_divide negative reciprocal deg2rad rad2deg degrees radians isclose
    allclose array_equal atleast_1d atleast_2d meshgrid diag trace tril triu searchsorted interp nanmin nanmax
    nanmean nansum average percentile quantile bincount flip roll finfo less greater equal not_equal less_equal
    greater_equal heaviside""".split()
)
LINALG_NAMES = ("norm", "det", "inv", "solve", "pinv", "eig", "eigh", "eigvals", "svd", "matrix_rank", "lstsq")
MATH_NAMES = tuple(
    """sqrt exp log log2 log10 log1p expm1 sin cos tan asin acos atan atan2 sinh cosh tanh hypot dist pi e tau
    inf nan isfinite isnan isinf isclose floor ceil trunc fabs copysign degrees radians fsum fmod pow""".split()
)
# Methods/attributes of values (arrays, lists, dicts, sets, numpy scalars, finfo) that reveal nothing of the
# interpreter. Deliberately absent: base, data, ctypes, view, flat, flags, setflags, tofile, tobytes, dump(s),
# getfield/setfield, format/format_map, mro, type, every frame/generator/traceback/code attribute.
VALUE_ATTRS = frozenset(
    """T shape ndim size dtype real imag copy reshape flatten ravel squeeze transpose swapaxes astype sum mean
    std var prod min max argmin argmax argsort sort clip round cumsum cumprod any all nonzero dot tolist item
    fill diagonal trace repeat take conj conjugate searchsorted is_integer append extend insert pop remove
    index count reverse clear get items keys values update setdefault add discard union intersection
    difference issubset issuperset eps tiny join split strip lower upper startswith endswith replace""".split()
)
# Creating an array larger than this is refused in-process (a memory bomb at training time).
MAX_CREATED_ELEMENTS = 100_000_000


class _Facade:
    """Read-only object exposing an explicit set of attributes (the ``np``/``math`` seen by generated code)."""

    __slots__ = ("_label", "_items")

    def __init__(self, label: str, items: dict) -> None:
        object.__setattr__(self, "_label", label)
        object.__setattr__(self, "_items", dict(items))

    def __getattr__(self, name: str):
        items = object.__getattribute__(self, "_items")
        if name in items:
            return items[name]
        raise AttributeError(f"{object.__getattribute__(self, '_label')}.{name} is not available in generated code")

    def __setattr__(self, name, value):
        raise AttributeError("the facade is read-only")

    def __repr__(self) -> str:
        return f"<{object.__getattribute__(self, '_label')} (restricted)>"


def _size_of(shape) -> int:
    dims = (shape,) if np.isscalar(shape) else tuple(shape)
    return math.prod(int(d) for d in dims)


def _check_created(n: int) -> None:
    if n > MAX_CREATED_ELEMENTS:
        raise MemoryError(f"refusing to create an array of {n} elements (limit {MAX_CREATED_ELEMENTS})")


def _guard_shape(fn):
    def guarded(shape, *args, **kwargs):
        _check_created(_size_of(shape))
        return fn(shape, *args, **kwargs)

    return guarded


def _guarded_arange(*args, **kwargs):
    nums = [a for a in args if np.isscalar(a)]
    if len(nums) == len(args) and 1 <= len(args) <= 3:
        start, stop, step = (0, args[0], 1) if len(args) == 1 else (args[0], args[1], args[2] if len(args) == 3 else 1)
        if step != 0:
            _check_created(max(0, math.ceil((float(stop) - float(start)) / float(step))))
    return np.arange(*args, **kwargs)


def _guarded_linspace(start, stop, num=50, *args, **kwargs):
    _check_created(int(num))
    return np.linspace(start, stop, num, *args, **kwargs)


def _guarded_eye(n, m=None, *args, **kwargs):
    _check_created(int(n) * int(n if m is None else m))
    return np.eye(n, m, *args, **kwargs)


def _guarded_tile(a, reps):
    _check_created(np.size(a) * _size_of(reps))
    return np.tile(a, reps)


def _guarded_repeat(a, repeats, axis=None):
    if np.ndim(repeats) == 0:
        n = np.size(a) * int(repeats)
    else:
        n = int(np.sum(repeats)) * (1 if axis is None else np.size(a) // max(1, np.shape(a)[axis]))
    _check_created(n)
    return np.repeat(a, repeats, axis=axis)


def _make_numpy_facade() -> _Facade:
    items = {n: getattr(np, n) for n in NUMPY_NAMES}
    items.update(
        zeros=_guard_shape(np.zeros),
        ones=_guard_shape(np.ones),
        full=_guard_shape(np.full),
        arange=_guarded_arange,
        linspace=_guarded_linspace,
        eye=_guarded_eye,
        identity=lambda n, *a, **k: _guarded_eye(n, None, *a, **k),
        tile=_guarded_tile,
        repeat=_guarded_repeat,
        linalg=_Facade("np.linalg", {n: getattr(np.linalg, n) for n in LINALG_NAMES}),
    )
    return _Facade("np", items)


NP_FACADE = _make_numpy_facade()
MATH_FACADE = _Facade("math", {n: getattr(math, n) for n in MATH_NAMES})


def _no_print(*args, **kwargs) -> None:
    """``print`` is accepted and ignored (no output channel for generated code)."""


_IMPORT_DENIED = ("numpy.f2py", "numpy.ctypeslib", "numpy.testing", "numpy.distutils", "numpy._pyinstaller")


def _numpy_internal_import(name, globals=None, locals=None, fromlist=(), level=0):
    """``__import__`` for numpy's own lazy imports from C (e.g. ``ndarray.sum(axis=...)`` first loads
    ``numpy._core._methods``): ``PyImport_Import`` looks ``__import__`` up in the builtins of the *calling*
    frame, i.e. the generated code's. Generated code cannot name it (dunder); it imports numpy internals
    only and returns None (the C caller reads ``sys.modules`` itself), so it hands out no module."""
    if level != 0 or not name.startswith("numpy.") or name.startswith(_IMPORT_DENIED):
        raise ImportError(f"import of {name!r} is not allowed")
    importlib.import_module(name)


SAFE_BUILTINS = {
    "abs": abs, "min": min, "max": max, "sum": sum, "len": len, "range": range, "enumerate": enumerate,
    "zip": zip, "map": map, "filter": filter, "float": float, "int": int, "bool": bool, "list": list,
    "tuple": tuple, "dict": dict, "set": set, "frozenset": frozenset, "round": round, "sorted": sorted,
    "reversed": reversed, "any": any, "all": all, "divmod": divmod, "pow": pow, "next": next, "iter": iter,
    "str": str, "slice": slice, "print": _no_print,
    "__import__": _numpy_internal_import,
    "ValueError": ValueError, "RuntimeError": RuntimeError, "ZeroDivisionError": ZeroDivisionError,
    "IndexError": IndexError, "AssertionError": AssertionError, "Exception": Exception,
}  # fmt: skip
FORBIDDEN_BUILTINS = frozenset(
    """exec eval compile open getattr setattr delattr hasattr globals locals vars __import__ input breakpoint help
    dir type object super memoryview isinstance issubclass id hash chr ord format classmethod staticmethod property
    exit quit bytearray callable repr ascii __builtins__ __loader__ __spec__""".split()
)
RESERVED_NAMES = frozenset({"np", "math"})


def _namespace_names(mode: str) -> frozenset[str]:
    return frozenset(api_names(mode)) | frozenset(CONSTANTS_DOC)


# ----------------------------------------------------------------------------------------------- AST allow-list
_ALLOWED_NODES = (
    ast.Module, ast.FunctionDef, ast.arguments, ast.arg, ast.Return, ast.Assign, ast.AugAssign, ast.For,
    ast.While, ast.If, ast.Expr, ast.Pass, ast.Break, ast.Continue, ast.Raise, ast.Assert, ast.Delete,
    ast.BoolOp, ast.NamedExpr, ast.BinOp, ast.UnaryOp, ast.Lambda, ast.IfExp, ast.Dict, ast.Set, ast.ListComp,
    ast.SetComp, ast.DictComp, ast.GeneratorExp, ast.Compare, ast.Call, ast.keyword, ast.FormattedValue,
    ast.JoinedStr, ast.Constant, ast.Attribute, ast.Subscript, ast.Starred, ast.Name, ast.List, ast.Tuple,
    ast.Slice, ast.comprehension, ast.expr_context, ast.boolop, ast.operator, ast.unaryop, ast.cmpop,
)  # fmt: skip
_REJECT_HINTS = {
    ast.Import: "import statements are not allowed: np and math are already provided",
    ast.ImportFrom: "import statements are not allowed: np and math are already provided",
    ast.ClassDef: "class definitions are not allowed",
    ast.AsyncFunctionDef: "async functions are not allowed",
    ast.Await: "await is not allowed",
    ast.AsyncFor: "async for is not allowed",
    ast.AsyncWith: "async with is not allowed",
    ast.With: "with statements are not allowed",
    ast.Try: "try/except is not allowed (errors are reported to you instead)",
    ast.Global: "global statements are not allowed",
    ast.Nonlocal: "nonlocal statements are not allowed",
    ast.Yield: "generator functions (yield) are not allowed",
    ast.YieldFrom: "generator functions (yield from) are not allowed",
    ast.Match: "match statements are not allowed",
}
if hasattr(ast, "TryStar"):
    _REJECT_HINTS[ast.TryStar] = "try/except* is not allowed"


def _strip_annotations(tree: ast.Module) -> ast.Module:
    """Drop annotations: they are never executed, so ``-> np.ndarray`` or ``List[int]`` need no checking."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            node.returns = None
            a = node.args
            for arg in [*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg]:
                if arg is not None:
                    arg.annotation = None
        for name in ("body", "orelse", "finalbody"):
            stmts = getattr(node, name, None)
            if isinstance(stmts, list):
                for i, stmt in enumerate(stmts):
                    if isinstance(stmt, ast.AnnAssign):
                        new = ast.Assign(targets=[stmt.target], value=stmt.value) if stmt.value else ast.Pass()
                        stmts[i] = ast.copy_location(new, stmt)
    return tree


def _bound_names(tree: ast.AST) -> set[str]:
    bound: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and isinstance(node.ctx, (ast.Store, ast.Del)):
            bound.add(node.id)
        elif isinstance(node, ast.FunctionDef):
            bound.add(node.name)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
    return bound


def _is_name(node: ast.AST, name: str) -> bool:
    return isinstance(node, ast.Name) and node.id == name


def _attribute_error(node: ast.Attribute) -> str | None:
    attr = node.attr
    if attr.startswith("_"):
        return f"attribute '{attr}' is not allowed (names starting with '_' are blocked)"
    if isinstance(node.ctx, (ast.Store, ast.Del)):
        return f"assigning or deleting attribute '{attr}' is not allowed"
    if _is_name(node.value, "np"):
        if attr in NUMPY_NAMES or attr == "linalg":
            return None
        return f"np.{attr} is not available (only a numeric subset of numpy is provided, no np.random or file/OS access)"
    if isinstance(node.value, ast.Attribute) and node.value.attr == "linalg" and _is_name(node.value.value, "np"):
        return None if attr in LINALG_NAMES else f"np.linalg.{attr} is not available"
    if _is_name(node.value, "math"):
        return None if attr in MATH_NAMES else f"math.{attr} is not available"
    if attr not in VALUE_ATTRS:
        return f"attribute '{attr}' is not allowed"
    return None


def _parse(source: str, filename: str) -> ast.Module:
    if not isinstance(source, str):
        raise ContractViolation(f"source must be a string, got {type(source).__name__}", None, filename)
    if len(source) > MAX_SOURCE_CHARS:
        raise UnsafeCode(f"source is too long ({len(source)} characters, limit {MAX_SOURCE_CHARS})", None, filename)
    try:
        return ast.parse(source, filename=filename)
    except SyntaxError as e:
        raise UnsafeCode(f"syntax error: {e.msg}", e.lineno, filename) from None
    except (RecursionError, MemoryError, ValueError) as e:
        raise UnsafeCode(f"cannot parse: {type(e).__name__}: {e}", None, filename) from None


def _check_tree(tree: ast.Module, filename: str, mode: str) -> None:
    """Raise :class:`UnsafeCode` for the first disallowed construct (in source order)."""
    problems: list[tuple[int, bool, int, int, str]] = []
    lines: dict[int, int] = {}  # nodes without a position (withitem, comprehension) take their parent's line
    for node in ast.walk(tree):
        line = getattr(node, "lineno", None) or lines.get(id(node), 0)
        for child in ast.iter_child_nodes(node):
            lines[id(child)] = getattr(child, "lineno", None) or line

    def bad(node: ast.AST, reason: str) -> None:
        # first in source order; of nested nodes starting at one place the innermost (``np.f2py`` of
        # ``np.f2py.subprocess.run``); nodes without their own position after the statement they are in
        own = getattr(node, "lineno", None)
        key = (own or lines.get(id(node), 0), own is None, getattr(node, "col_offset", 0), getattr(node, "end_col_offset", 0))
        problems.append((*key, reason))

    api = _namespace_names(mode)
    bound = _bound_names(tree)
    known = bound | set(SAFE_BUILTINS) | api | RESERVED_NAMES

    for stmt in tree.body:
        if isinstance(stmt, ast.FunctionDef):
            continue
        if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and isinstance(stmt.value.value, str):
            continue  # docstring
        if isinstance(stmt, (ast.Assign, ast.Pass)):
            for sub in ast.walk(stmt):
                if isinstance(sub, ast.Name) and isinstance(sub.ctx, ast.Store) and (sub.id in api | set(SAFE_BUILTINS)):
                    bad(sub, f"module-level assignment to the reserved name '{sub.id}'")
                elif isinstance(sub, ast.Name) and isinstance(sub.ctx, ast.Load) and sub.id in api:
                    bad(sub, f"'{sub.id}' is only available inside functions (it depends on the state); use it there")
            continue
        hint = _REJECT_HINTS.get(type(stmt))
        bad(stmt, hint or f"only function definitions and constant assignments are allowed at module level, not {type(stmt).__name__}")

    for node in ast.walk(tree):
        if not isinstance(node, _ALLOWED_NODES):
            bad(node, _REJECT_HINTS.get(type(node), f"{type(node).__name__} is not allowed"))
            continue
        if isinstance(node, ast.Name):
            if node.id.startswith("__"):
                bad(node, f"name '{node.id}' is not allowed (dunder names are blocked)")
            elif isinstance(node.ctx, ast.Store) and node.id in RESERVED_NAMES:
                bad(node, f"'{node.id}' is reserved (the provided module facade)")
            elif isinstance(node.ctx, ast.Load) and node.id not in known:
                if node.id in FORBIDDEN_BUILTINS:
                    bad(node, f"'{node.id}' is not available in generated code")
                else:
                    bad(node, f"unknown name '{node.id}' (not defined, not a basic API and not an allowed builtin)")
        elif isinstance(node, ast.Attribute):
            reason = _attribute_error(node)
            if reason:
                bad(node, reason)
        elif isinstance(node, ast.Constant):
            if isinstance(node.value, (str, bytes)) and ("__" in node.value if isinstance(node.value, str) else b"__" in node.value):
                bad(node, "string constants containing '__' are not allowed")
        elif isinstance(node, (ast.FunctionDef, ast.Lambda)):
            if isinstance(node, ast.FunctionDef):
                if node.decorator_list:
                    bad(node.decorator_list[0], "decorators are not allowed")
                if node.name.startswith("__"):
                    bad(node, f"function name '{node.name}' is not allowed")
            if node.args.posonlyargs:
                bad(node, "positional-only parameters are not allowed")
        elif isinstance(node, ast.arg):
            if node.arg.startswith("__"):
                bad(node, f"parameter name '{node.arg}' is not allowed")
            elif node.arg in RESERVED_NAMES:
                bad(node, f"'{node.arg}' is reserved (the provided module facade)")
        elif isinstance(node, ast.comprehension) and node.is_async:
            bad(node, "async comprehensions are not allowed")
        elif isinstance(node, ast.Delete):
            for target in node.targets:
                if isinstance(target, ast.Attribute):
                    bad(target, "deleting attributes is not allowed")
        elif isinstance(node, ast.BinOp):
            reason = _constant_bomb(node)
            if reason:
                bad(node, reason)
    if problems:
        line, *_, reason = min(problems)
        raise UnsafeCode(reason, line or None, filename)


_HUGE = object()


def _const_int(node: ast.AST):
    """Value of a constant integer expression, ``_HUGE`` when it would exceed 10^4 bits, None if not constant."""
    if isinstance(node, ast.Constant):
        return node.value if isinstance(node.value, int) and not isinstance(node.value, bool) else None
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        v = _const_int(node.operand)
        return -v if isinstance(v, int) else v
    if not (isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Pow, ast.Mult, ast.Add, ast.Sub, ast.LShift))):
        return None
    a, b = _const_int(node.left), _const_int(node.right)
    if a is None or b is None:
        return None
    if a is _HUGE or b is _HUGE:
        return _HUGE
    bits = _result_bits(node.op, a, b)
    if bits > 10_000:
        return _HUGE
    try:
        value = {ast.Pow: lambda: a**b, ast.Mult: lambda: a * b, ast.Add: lambda: a + b,
                 ast.Sub: lambda: a - b, ast.LShift: lambda: a << b}[type(node.op)]()  # fmt: skip
    except (ValueError, ZeroDivisionError, OverflowError):
        return None
    return value if isinstance(value, int) else None


def _result_bits(op: ast.operator, a: int, b: int) -> float:
    if isinstance(op, ast.Pow):
        return b * math.log2(abs(a)) if b > 0 and abs(a) > 1 else 1
    if isinstance(op, ast.LShift):
        return a.bit_length() + max(b, 0)
    return a.bit_length() + b.bit_length()


def _constant_bomb(node: ast.BinOp) -> str | None:
    """Constant integer powers/shifts with absurdly large results: they run in C, ignoring signals, at any
    stage (also in-process at training time), so they are refused statically."""
    if not isinstance(node.op, (ast.Pow, ast.LShift)):
        return None
    a, b = _const_int(node.left), _const_int(node.right)
    if a is None or b is None:
        return None
    if a is _HUGE or b is _HUGE or _result_bits(node.op, a, b) > 100_000:
        return f"constant integer {'power' if isinstance(node.op, ast.Pow) else 'shift'} with a huge result"
    return None


def _entry_point(tree: ast.Module, filename: str, mode: str, kind: str) -> ast.FunctionDef:
    name = KIND_ENTRY[kind]
    params = ENTRY_POINTS[mode][name]
    wanted = f"{name}({', '.join(params)})"
    defs = [s for s in tree.body if isinstance(s, ast.FunctionDef) and s.name == name]
    if not defs:
        raise ContractViolation(f"missing function: the {kind} must define `def {wanted}:` at module level", None, filename)
    fn = defs[-1]
    a = fn.args
    got = f"{name}({ast.unparse(a)})"
    if a.vararg or a.kwarg or a.kwonlyargs or a.posonlyargs or a.defaults or len(a.args) != len(params):
        raise ContractViolation(f"wrong signature `{got}`: expected `{wanted}` ({mode} mode)", fn.lineno, filename)
    return fn


def _check_mode_kind(mode: str, kind: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if kind not in KIND_ENTRY:
        raise ValueError(f"kind must be one of {tuple(KIND_ENTRY)}, got {kind!r}")


def _validated(source: str, filename: str, mode: str, kind: str) -> tuple[ast.Module, int]:
    """Parse + allow-list + entry point; returns the annotation-free tree and the entry point's line."""
    _check_mode_kind(mode, kind)
    with AST_LOCK:
        tree = _strip_annotations(_parse(source, filename))
    try:
        _check_tree(tree, filename, mode)
    except RecursionError:
        raise UnsafeCode("expressions are nested too deeply", None, filename) from None
    return tree, _entry_point(tree, filename, mode, kind).lineno


def validate_source(source: str, filename: str, mode: str, kind: str) -> None:
    """Static validation of one generated source (``kind``: ``"policy"`` or ``"reward"``).

    Raises :class:`UnsafeCode` (first disallowed construct, with its line) or :class:`ContractViolation`
    (missing entry point or wrong parameters, per :data:`lamarl.functions.api.ENTRY_POINTS`).
    """
    _validated(source, filename, mode, kind)


# ----------------------------------------------------------------------------------------------- execution
class _SandboxTimeout(BaseException):
    """Raised by the alarm handler; a BaseException so nothing on the way down swallows it."""


def _raise_timeout(signum, frame):
    raise _SandboxTimeout()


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
    old_handler = signal.signal(signal.SIGALRM, _raise_timeout)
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


class _Program:
    """One validated source executed into its own minimal globals."""

    def __init__(self, source: str, filename: str, mode: str, kind: str, *, wall_seconds: float | None, max_elements: int):
        tree, self.def_line = _validated(source, filename, mode, kind)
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
        except _SandboxTimeout as e:
            limit = f"wall-clock limit of {self.wall_seconds:g} s" if self.wall_seconds else "time limit"
            raise Timeout(f"{limit} exceeded", _generated_line(e.__traceback__, self.filename), self.filename) from None
        except FunctionError as e:
            if e.filename is None:
                e.filename = self.filename
            raise
        except MemoryError as e:
            raise ResourceLimit(f"out of memory: {e}" if str(e) else "out of memory", _generated_line(e.__traceback__, self.filename), self.filename) from None
        except Exception as e:
            line = _generated_line(e.__traceback__, self.filename)
            raise FunctionRuntimeError(f"{type(e).__name__}: {e}", line, self.filename) from None

    def raw(self, snapshot: Snapshot, *, reverse: bool = False) -> np.ndarray:
        """Outputs for every robot as float64 ``[E, N, 2]`` (policy) or ``[E, N]`` (reward), unchecked values."""
        return self._guarded(lambda: self._run(snapshot, reverse))

    def _run(self, snapshot: Snapshot, reverse: bool) -> np.ndarray:
        n_envs, n_robots = snapshot.n_envs, snapshot.n_robots
        tail = (2,) if self.kind == "policy" else ()
        namespace, api = api_namespace(snapshot, self.mode)
        self.globals.update(namespace)
        fn = self.fn
        if self.mode == "batched":
            return self._as_output(fn(), (n_envs, n_robots, *tail), "")
        out = np.empty((n_envs, n_robots, *tail))
        envs = range(n_envs - 1, -1, -1) if reverse else range(n_envs)
        robots = range(n_robots - 1, -1, -1) if reverse else range(n_robots)
        for e in envs:
            api.bind(e)
            self.globals["l_cell"] = float(snapshot.l_cell[e])
            for i in robots:
                out[e, i] = self._as_output(fn(i), tail, f" for env {e}, robot {i}")
        return out

    def _as_output(self, value, shape: tuple, where: str) -> np.ndarray:
        name = KIND_ENTRY[self.kind]
        try:
            arr = np.asarray(value)
        except MemoryError:
            raise
        except Exception as e:
            raise ContractViolation(f"{name} returned {type(value).__name__} that is not an array ({e})", self.def_line, self.filename) from None
        if arr.size > self.max_elements:
            raise ResourceLimit(f"{name} returned {arr.size} elements (limit {self.max_elements})", self.def_line, self.filename)
        if arr.dtype.kind not in "biuf":
            raise ContractViolation(f"{name} returned dtype {arr.dtype}{where}; expected numbers (float or bool)", self.def_line, self.filename)
        if self.mode == "robot" and self.kind == "reward" and arr.shape == (1,):
            arr = arr.reshape(())
        if arr.shape != shape:
            raise ContractViolation(f"{name} returned shape {arr.shape}{where}, expected {shape}", self.def_line, self.filename)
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


def _changed_state(before: dict, after: dict) -> str | None:
    """Name of the first module-level value or default argument that changed, if any."""
    for name in sorted(set(before) | set(after)):
        if name not in before or name not in after or not _same_state(before[name], after[name]):
            return name
    return None


def _check_values(kind: str, values: np.ndarray, *, line: int | None, filename: str) -> np.ndarray:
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

    def __init__(self, policy: _Program | None, reward: _Program, mode: str) -> None:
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
        return _check_values("policy", p.raw(snapshot), line=p.def_line, filename=p.filename)

    def reward(self, snapshot: Snapshot) -> np.ndarray:
        """Sparse rewards ``[E, N]`` float64 with values in {0, 1}."""
        r = self._reward
        return _check_values("reward", r.raw(snapshot), line=r.def_line, filename=r.filename)


def compile_functions(
    policy_source: str | None,
    reward_source: str,
    mode: str,
    *,
    policy_filename: str = "policy.py",
    reward_filename: str = "reward.py",
    wall_seconds: float | None = Limits.wall_seconds,
    max_output_elements: int = Limits.max_output_elements,
) -> CompiledFunctions:
    """Validate and load generated functions in-process (``policy_source=None``: a reward-only bundle).

    Run :func:`check_functions` first: in-process execution has no OS-level limits.
    """
    opts = dict(wall_seconds=wall_seconds, max_elements=max_output_elements)
    reward = _Program(reward_source, reward_filename, mode, "reward", **opts)
    policy = None if policy_source is None else _Program(policy_source, policy_filename, mode, "policy", **opts)
    return CompiledFunctions(policy, reward, mode)


# ----------------------------------------------------------------------------------------------- seccomp
_SECCOMP_RET_ALLOW = 0x7FFF0000
_SECCOMP_RET_KILL_PROCESS = 0x80000000
_SECCOMP_RET_ERRNO = 0x00050000
_EPERM, _ENOSYS = 1, 38
_CLONE_THREAD = 0x00010000
_OPEN_WRITE_FLAGS = 0o1 | 0o2 | 0o100 | 0o1000 | 0o2000  # O_WRONLY O_RDWR O_CREAT O_TRUNC O_APPEND
_COMMON_NEW = [424, 425, 426, 427, 428, 429, 430, 431, 432, 433, 434, 438, 440, 442, 447, 452]
_SECCOMP_TABLES = {
    # arch: (AUDIT_ARCH, denied with EPERM, clone, open (flags: arg 1) or None, openat (flags: arg 2), prlimit64)
    "x86_64": (
        0xC000003E,
        [29, 30, 31, 41, 42, 43, 44, 46, 49, 50, 53, 57, 58, 59, 62, 64, 65, 66, 67, 68, 69, 70, 71, 76, 77, 82, 83,
         84, 85, 86, 87, 88, 90, 91, 92, 93, 94, 101, 129, 132, 133, 155, 160, 161, 163, 165, 166, 167, 168, 169,
         170, 171, 172, 173, 175, 176, 179, 188, 189, 190, 197, 198, 199, 200, 220, 234, 235, 240, 241, 242, 243,
         244, 245, 246, 248, 249, 250, 258, 259, 260, 261, 263, 264, 265, 266, 268, 272, 280, 288, 297, 298, 300,
         303, 304, 308, 310, 311, 312, 313, 316, 317, 319, 320, 321, 322, 323] + _COMMON_NEW,
        56, 2, 257, 302,
    ),
    "aarch64": (
        0xC00000B7,
        [5, 6, 7, 14, 15, 16, 33, 34, 35, 36, 37, 38, 39, 40, 41, 45, 46, 51, 52, 53, 54, 55, 60, 88, 89, 97, 104,
         105, 106, 117, 129, 130, 131, 138, 142, 161, 162, 164, 180, 181, 182, 183, 184, 185, 186, 187, 188, 189,
         190, 191, 192, 193, 194, 195, 196, 197, 198, 199, 200, 201, 202, 203, 206, 211, 217, 218, 219, 221, 224,
         225, 240, 241, 242, 262, 264, 265, 268, 270, 271, 272, 273, 276, 277, 279, 280, 281, 282] + _COMMON_NEW,
        220, None, 56, 261,
    ),
}  # fmt: skip
_SECCOMP_SYSCALL = {"x86_64": 317, "aarch64": 277}


def _bpf_program(arch: str) -> list[tuple[int, int, int, int]]:
    audit_arch, denied, nr_clone, nr_open, nr_openat, nr_prlimit = _SECCOMP_TABLES[arch]
    LD, JEQ, JGE, JSET, RET = 0x20, 0x15, 0x35, 0x45, 0x06
    eperm, enosys = _SECCOMP_RET_ERRNO | _EPERM, _SECCOMP_RET_ERRNO | _ENOSYS
    prog = [(LD, 0, 0, 4), (JEQ, 1, 0, audit_arch), (RET, 0, 0, _SECCOMP_RET_KILL_PROCESS), (LD, 0, 0, 0)]
    if arch == "x86_64":
        prog += [(JGE, 0, 1, 0x40000000), (RET, 0, 0, eperm)]  # the x32 ABI
    for nr in sorted(set(denied)):
        prog += [(JEQ, 0, 1, nr), (RET, 0, 0, eperm)]
    for nr in (435, 437):  # clone3, openat2: ENOSYS so that libc falls back to the filtered clone/openat
        prog += [(JEQ, 0, 1, nr), (RET, 0, 0, enosys)]
    # clone: threads only
    prog += [(JEQ, 0, 4, nr_clone), (LD, 0, 0, 16), (JSET, 0, 1, _CLONE_THREAD), (RET, 0, 0, _SECCOMP_RET_ALLOW), (RET, 0, 0, eperm)]
    # open/openat: read-only
    for nr, flags_offset in ((nr_open, 24), (nr_openat, 32)):
        if nr is not None:
            prog += [(JEQ, 0, 4, nr), (LD, 0, 0, flags_offset), (JSET, 0, 1, _OPEN_WRITE_FLAGS), (RET, 0, 0, eperm), (RET, 0, 0, _SECCOMP_RET_ALLOW)]
    # prlimit64: queries only (new_limit pointer, arg 2, must be NULL)
    prog += [(JEQ, 0, 6, nr_prlimit), (LD, 0, 0, 32), (JEQ, 0, 3, 0), (LD, 0, 0, 36), (JEQ, 0, 1, 0),
             (RET, 0, 0, _SECCOMP_RET_ALLOW), (RET, 0, 0, eperm)]  # fmt: skip
    prog.append((RET, 0, 0, _SECCOMP_RET_ALLOW))
    return prog


def _install_seccomp() -> str | None:
    """Install the filter on every thread of this process; returns None on success or why it failed."""
    arch = platform.machine()
    if sys.platform != "linux" or arch not in _SECCOMP_TABLES:
        return f"seccomp unsupported on {sys.platform}/{arch}"

    class SockFilter(ctypes.Structure):
        _fields_ = [("code", ctypes.c_ushort), ("jt", ctypes.c_ubyte), ("jf", ctypes.c_ubyte), ("k", ctypes.c_uint)]

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(SockFilter))]

    insns = _bpf_program(arch)
    array = (SockFilter * len(insns))(*[SockFilter(*i) for i in insns])
    prog = SockFprog(len(insns), array)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
        libc.syscall.restype = ctypes.c_long
        if libc.prctl(38, 1, 0, 0, 0) != 0:  # PR_SET_NO_NEW_PRIVS
            return f"prctl(PR_SET_NO_NEW_PRIVS) failed: errno {ctypes.get_errno()}"
        # seccomp(SECCOMP_SET_MODE_FILTER, SECCOMP_FILTER_FLAG_TSYNC, &prog); prctl fallback filters one thread
        rc = libc.syscall(ctypes.c_long(_SECCOMP_SYSCALL[arch]), ctypes.c_ulong(1), ctypes.c_ulong(1), ctypes.byref(prog))
        if rc != 0:
            rc = libc.prctl(22, 2, ctypes.cast(ctypes.pointer(prog), ctypes.c_void_p).value, 0, 0)
            if rc != 0:
                return f"prctl(PR_SET_SECCOMP) failed: errno {ctypes.get_errno()}"
    except (OSError, AttributeError) as e:
        return f"seccomp unavailable: {e}"
    return None


# Landlock (Linux >= 5.13): after start-up the child may read only the interpreter's own files (stdlib,
# site-packages, the package source) for numpy's lazy imports -- not /proc/<parent>/environ or mem, not
# the user's home, not /etc -- and may create, write or remove nothing.
_LANDLOCK_SYSCALLS = {"x86_64": (444, 445, 446), "aarch64": (444, 445, 446)}
_LANDLOCK_FS_READ = (1 << 2) | (1 << 3)  # READ_FILE | READ_DIR
_LANDLOCK_FS_BITS_BY_ABI = {1: 13, 2: 14, 3: 15, 4: 15, 5: 16}  # number of handled access bits per ABI


def _install_landlock(read_roots: list[str]) -> str | None:
    """Restrict file-system access to reading beneath ``read_roots``; None on success or why it failed."""
    arch = platform.machine()
    if sys.platform != "linux" or arch not in _LANDLOCK_SYSCALLS:
        return f"landlock unsupported on {sys.platform}/{arch}"
    nr_create, nr_add, nr_restrict = _LANDLOCK_SYSCALLS[arch]
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.syscall.restype = ctypes.c_long
        abi = libc.syscall(ctypes.c_long(nr_create), None, ctypes.c_size_t(0), ctypes.c_uint(1))  # ..._VERSION
        if abi < 1:
            return f"landlock unavailable: errno {ctypes.get_errno()}"
        handled = (1 << _LANDLOCK_FS_BITS_BY_ABI.get(abi, 16)) - 1
        attr = struct.pack("<Q", handled)  # struct landlock_ruleset_attr: handled_access_fs only
        ruleset = libc.syscall(ctypes.c_long(nr_create), ctypes.c_char_p(attr), ctypes.c_size_t(len(attr)), ctypes.c_uint(0))
        if ruleset < 0:
            return f"landlock_create_ruleset failed: errno {ctypes.get_errno()}"
        try:
            for root in read_roots:
                try:
                    fd = os.open(root, os.O_PATH | os.O_CLOEXEC)
                except OSError:
                    continue
                try:
                    access = _LANDLOCK_FS_READ if os.path.isdir(root) else (1 << 2)
                    rule = struct.pack("<Qi", access, fd)  # struct landlock_path_beneath_attr (packed)
                    if libc.syscall(ctypes.c_long(nr_add), ctypes.c_int(ruleset), ctypes.c_int(1), ctypes.c_char_p(rule), ctypes.c_uint(0)) != 0:
                        return f"landlock_add_rule({root}) failed: errno {ctypes.get_errno()}"
                finally:
                    os.close(fd)
            if libc.prctl(38, 1, 0, 0, 0) != 0:  # PR_SET_NO_NEW_PRIVS
                return f"prctl(PR_SET_NO_NEW_PRIVS) failed: errno {ctypes.get_errno()}"
            if libc.syscall(ctypes.c_long(nr_restrict), ctypes.c_int(ruleset), ctypes.c_uint(0)) != 0:
                return f"landlock_restrict_self failed: errno {ctypes.get_errno()}"
        finally:
            os.close(ruleset)
    except (OSError, AttributeError) as e:
        return f"landlock unavailable: {e}"
    return None


def _interpreter_read_roots() -> list[str]:
    roots = {sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix, str(Path(__file__).resolve().parents[2])}
    roots.update(p for p in sys.path if p and os.path.isdir(p))
    return sorted(roots)


# ----------------------------------------------------------------------------------------------- child process
# Frames on the child's output pipe: 1-byte type, 4-byte big-endian length, payload.
#   L: JSON {"layers": [...], "notes": [...]}  (written before any generated code runs)
#   P: JSON {"kind", "pass", "snapshot"}      (evaluation started: attributes a kill to a function)
#   R: JSON result record; A: float64 array bytes belonging to the preceding R record
_FRAME_HEADER = struct.Struct(">cI")


def _frame(kind: bytes, payload: bytes) -> bytes:
    return _FRAME_HEADER.pack(kind, len(payload)) + payload


def _harden(limits: dict, seccomp: bool = True) -> tuple[list[str], list[str], int]:
    """Child side: rlimits, fds, landlock, seccomp. Returns (layers, notes, output fd)."""
    import resource

    layers, notes = [], []
    mem = int(limits["memory_mb"]) * 2**20
    cpu = max(1, math.ceil(limits["cpu_seconds"]))
    for layer, res, value in (
        ("rlimit-as", resource.RLIMIT_AS, (mem, mem)),
        ("rlimit-cpu", resource.RLIMIT_CPU, (cpu, cpu + 1)),
        ("rlimit-fsize", resource.RLIMIT_FSIZE, (0, 0)),
        ("rlimit-core", resource.RLIMIT_CORE, (0, 0)),
    ):
        try:
            resource.setrlimit(res, value)
            layers.append(layer)
        except (ValueError, OSError) as e:
            notes.append(f"{layer} unavailable: {e}")
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead of killing us
    out_fd = os.dup(1)
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 0)
    os.dup2(devnull, 1)
    why = _install_landlock(_interpreter_read_roots())
    if why is None:
        layers.append("landlock")
    else:
        notes.append(why)
    why = _install_seccomp() if seccomp else "seccomp disabled by the caller"
    if why is None:
        layers.append("seccomp")
    else:
        notes.append(why)
    return layers, notes, out_fd


def _child_main() -> None:
    import pickle
    import warnings

    payload = pickle.load(sys.stdin.buffer)  # from the trusted parent
    layers, notes, out_fd = _harden(payload["limits"], seccomp=payload.get("seccomp", True))
    out = os.fdopen(out_fd, "wb", buffering=0)

    def send(kind: bytes, obj) -> None:
        out.write(_frame(kind, obj if isinstance(obj, bytes) else json.dumps(obj).encode()))

    send(b"L", {"layers": layers, "notes": notes})
    warnings.simplefilter("ignore")
    signal.signal(signal.SIGALRM, _raise_timeout)
    signal.signal(signal.SIGPROF, _raise_timeout)
    signal.setitimer(signal.ITIMER_REAL, max(0.2, payload["wall_budget"] - 0.6))
    used = time.process_time()
    signal.setitimer(signal.ITIMER_PROF, max(0.2, payload["limits"]["cpu_seconds"] - used - 0.3))
    if "probe" in payload:
        _child_probe(payload["probe"], send)
    else:
        _child_evaluate(payload, send)
    signal.setitimer(signal.ITIMER_REAL, 0)
    signal.setitimer(signal.ITIMER_PROF, 0)
    out.close()
    os._exit(0)


def _child_probe(code: str, send) -> None:
    """Tests only: run trusted, unvalidated code under the OS layers to show what they stop."""
    scope: dict = {}
    try:
        exec(code, scope)
        send(b"R", {"probe": scope.get("result")})
    except BaseException as e:  # noqa: BLE001 - reported to the test
        send(b"R", {"probe_error": f"{type(e).__name__}: {e}"})


def _error_record(e: FunctionError) -> dict:
    return {"status": "error", "type": type(e).__name__, "reason": e.reason, "line": e.line}


def _child_evaluate(payload: dict, send) -> None:
    """Load each program, then run every program on every snapshot twice (the second time with robots in
    reverse order: a deterministic function of the state does not care), streaming one record per call."""
    mode, snapshots = payload["mode"], payload["snapshots"]
    max_elements = payload["limits"]["max_output_elements"]
    programs: dict[str, _Program] = {}
    baseline: dict[str, dict] = {}
    record: dict = {}
    try:
        for kind, (source, filename) in payload["sources"].items():
            record = {"kind": kind, "pass": -1, "snapshot": -1}
            send(b"P", record)
            try:
                programs[kind] = _Program(source, filename, mode, kind, wall_seconds=None, max_elements=max_elements)
                baseline[kind] = programs[kind].state()
            except FunctionError as e:
                send(b"R", {**record, **_error_record(e)})
                if isinstance(e, Timeout):
                    return
        for pass_index in (0, 1):
            for k, snapshot in enumerate(snapshots):
                for kind in list(programs):
                    record = {"kind": kind, "pass": pass_index, "snapshot": k}
                    send(b"P", record)
                    start = time.perf_counter()
                    try:
                        values = programs[kind].raw(snapshot, reverse=pass_index == 1)
                    except FunctionError as e:
                        send(b"R", {**record, **_error_record(e)})
                        if isinstance(e, Timeout):
                            return  # the time budget is spent: stop, blaming nobody else
                        del programs[kind]
                        continue
                    values = np.ascontiguousarray(values, dtype="<f8")
                    send(b"R", {**record, "status": "ok", "shape": list(values.shape), "seconds": time.perf_counter() - start})
                    send(b"A", values.tobytes())
        for kind, program in programs.items():  # hidden state that did not (yet) change an output
            changed = _changed_state(baseline[kind], program.state())
            if changed:
                reason = f"keeps state between calls: {changed.split()[0]!r} changed; the functions must be pure"
                send(b"R", {"kind": kind, "pass": -1, "snapshot": -1, "status": "error", "type": "ContractViolation",
                            "reason": reason, "line": program.def_line})  # fmt: skip
    except _SandboxTimeout:  # the alarm fired in harness code between calls
        send(b"R", {**record, "status": "error", "type": "Timeout", "reason": "time limit exceeded", "line": None})


def _read_frames(data: bytes) -> list[tuple[bytes, bytes]]:
    frames, pos = [], 0
    while pos + _FRAME_HEADER.size <= len(data):
        kind, length = _FRAME_HEADER.unpack_from(data, pos)
        pos += _FRAME_HEADER.size
        if pos + length > len(data):
            break  # truncated by a kill
        frames.append((kind, data[pos : pos + length]))
        pos += length
    return frames


def _child_env() -> dict[str, str]:
    env = {"PATH": "/usr/bin:/bin", "LANG": "C.UTF-8", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    for key in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        if key in os.environ:
            env[key] = os.environ[key]
    return env


@dataclass
class _ChildRun:
    frames: list[tuple[bytes, bytes]]
    returncode: int | None
    timed_out: bool
    output_exceeded: bool
    cpu_seconds: float
    wall_seconds: float
    stderr: str


def _run_child(payload: dict, limits: Limits, output_cap: int) -> _ChildRun:
    """Start the sandbox interpreter, exchange data under the wall-clock deadline, kill and reap it."""
    import pickle

    start = time.monotonic()
    deadline = start + limits.wall_seconds
    src_root = str(Path(__file__).resolve().parents[2])
    bootstrap = f"import sys; sys.path.insert(0, {src_root!r}); from lamarl.functions.sandbox import _child_main; _child_main()"
    payload = {**payload, "limits": asdict(limits), "wall_budget": limits.wall_seconds - 0.3}
    data_in = pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL)
    workdir = tempfile.mkdtemp(prefix="lamarl-sandbox-")
    try:
        try:
            proc = subprocess.Popen(
                [sys.executable, "-I", "-B", "-c", bootstrap, f"lamarl-sandbox-of-{os.getpid()}"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                cwd=workdir, env=_child_env(), close_fds=True, start_new_session=True,
            )  # fmt: skip
        except OSError as e:
            raise SandboxUnavailable(f"cannot start the sandbox interpreter {sys.executable}: {e}") from e
        reaped = False
        try:
            out, err, timed_out, exceeded = _exchange(proc, data_in, deadline, output_cap)
            returncode, cpu = _reap(proc, 0.0 if (timed_out or exceeded) else deadline + 1.0)
            reaped = True
        finally:
            if not reaped:  # interrupted (e.g. KeyboardInterrupt): leave nothing running
                _reap(proc, 0.0)
            for stream in (proc.stdin, proc.stdout, proc.stderr):
                if not stream.closed:
                    stream.close()
        return _ChildRun(_read_frames(out), returncode, timed_out, exceeded, cpu, time.monotonic() - start,
                         err.decode("utf-8", "replace"))  # fmt: skip
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def _exchange(proc: subprocess.Popen, data_in: bytes, deadline: float, output_cap: int) -> tuple[bytes, bytes, bool, bool]:
    """Write the payload and read stdout (at most ``output_cap`` bytes) and stderr (first 64 KiB) until EOF,
    the deadline, or shortly after the child exits (a grandchild may hold the pipes open).
    Returns (stdout, stderr, timed_out, output_exceeded)."""
    out, err = bytearray(), bytearray()
    view, written = memoryview(data_in), 0
    open_readers, drain_until = 2, None
    os.set_blocking(proc.stdin.fileno(), False)
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdin, selectors.EVENT_WRITE)
        sel.register(proc.stdout, selectors.EVENT_READ)
        sel.register(proc.stderr, selectors.EVENT_READ)
        while open_readers:
            now = time.monotonic()
            if drain_until is None and _exited(proc.pid):
                drain_until = now + 0.2
            if drain_until is not None and now > drain_until:
                break
            if now >= deadline:
                return bytes(out), bytes(err), True, False
            events = sel.select(timeout=min(deadline - now, 0.05 if drain_until else 0.25))
            if not events and drain_until is not None:
                break
            for key, _ in events:
                if key.fileobj is proc.stdin:
                    try:
                        written += os.write(proc.stdin.fileno(), view[written : written + 65536])
                    except OSError:  # the child stopped reading (it died): nothing more to send
                        written = len(view)
                    if written >= len(view):
                        sel.unregister(proc.stdin)
                        proc.stdin.close()
                    continue
                chunk = os.read(key.fileobj.fileno(), 1 << 20)
                if not chunk:
                    sel.unregister(key.fileobj)
                    open_readers -= 1
                elif key.fileobj is proc.stdout:
                    out += chunk
                    if len(out) > output_cap:
                        return bytes(out), bytes(err), False, True
                elif len(err) < 65536:
                    err += chunk
    return bytes(out), bytes(err), False, False


def _exited(pid: int) -> bool:
    """Whether the child has exited, without reaping it."""
    try:
        return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return True


def _reap(proc: subprocess.Popen, deadline: float) -> tuple[int | None, float]:
    """Wait (without reaping) until the child exits or ``deadline``, kill its process group, then reap it.

    Killing before reaping keeps the group id from being reused; it also removes any grandchildren.
    """
    while time.monotonic() < deadline and not _exited(proc.pid):
        time.sleep(0.005)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    try:
        _, status, usage = os.wait4(proc.pid, 0)
    except ChildProcessError:
        return proc.returncode, 0.0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, usage.ru_utime + usage.ru_stime


def _probe_child(code: str, limits: Limits = Limits(), *, seccomp: bool = True) -> dict:
    """Run trusted, unvalidated ``code`` (it sets ``result`` to JSON-able data) in the sandboxed child.

    For tests of the OS layers independent of the AST layer; never pass generated code here.
    """
    run = _run_child({"probe": code, "seccomp": seccomp}, limits, output_cap=1 << 20)
    report = {"layers": [], "notes": [], "result": None, "error": None, "returncode": run.returncode,
              "timed_out": run.timed_out, "stderr": run.stderr}  # fmt: skip
    for kind, body in run.frames:
        obj = json.loads(body)
        if kind == b"L":
            report["layers"], report["notes"] = obj.get("layers", []), obj.get("notes", [])
        elif kind == b"R":
            report["result"], report["error"] = obj.get("probe"), obj.get("probe_error")
    return report


# ----------------------------------------------------------------------------------------------- check_functions
@dataclass
class CheckReport:
    """Outcome of :func:`check_functions`. ``layers``: the protection layers that were active."""

    ok: bool
    errors: list[FunctionError]
    layers: list[str]
    policy_stats: dict = field(default_factory=dict)
    reward_stats: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


_HOST_LAYERS = ["ast-allowlist", "minimal-namespace", "child-process", "isolated-interpreter", "no-env-secrets",
                "tmp-cwd", "wall-kill", "output-cap"]  # fmt: skip
_EXPECTED_SHAPE = {"policy": lambda s: (s.n_envs, s.n_robots, 2), "reward": lambda s: (s.n_envs, s.n_robots)}


def check_functions(
    policy_source: str | None,
    reward_source: str,
    mode: str,
    snapshots: list[Snapshot],
    limits: Limits = Limits(),
    *,
    policy_filename: str = "policy.py",
    reward_filename: str = "reward.py",
) -> CheckReport:
    """Static validation, then every function on every snapshot (twice, for determinism) in a sandboxed child.

    Never raises for bad generated code: each problem is a typed :class:`FunctionError` in ``errors`` (at
    most one per function). Returns within about ``limits.wall_seconds`` + 1 s whatever the code does.
    Raises :class:`SandboxUnavailable` only when the sandbox interpreter itself cannot run.
    """
    sources = {"reward": (reward_source, reward_filename)}
    if policy_source is not None:
        sources = {"policy": (policy_source, policy_filename), **sources}
    errors: list[FunctionError] = []
    def_lines: dict[str, int] = {}
    for kind, (source, filename) in sources.items():
        try:
            def_lines[kind] = _validated(source, filename, mode, kind)[1]
        except FunctionError as e:
            errors.append(e)
    if errors:
        return CheckReport(False, errors, ["ast-allowlist"])

    snapshots = list(snapshots)
    array_bytes = sum(8 * math.prod(_EXPECTED_SHAPE[k](s)) for s in snapshots for k in sources)
    output_cap = 2 * array_bytes + 4096 * (2 * len(snapshots) + 1) * len(sources) + 65536
    run = _run_child({"mode": mode, "sources": sources, "snapshots": snapshots}, limits, output_cap)
    try:
        layers, notes, records, running = _parse_child_output(run.frames)
    except (ValueError, TypeError) as e:
        layers, notes, records, running = [], [], [], None
        errors.append(FunctionRuntimeError(f"the sandboxed process produced malformed output ({e})", None, reward_filename))
    if not any(kind == b"L" for kind, _ in run.frames) and not (run.timed_out or run.output_exceeded):
        raise SandboxUnavailable(
            f"the sandbox process failed before running generated code (exit {run.returncode}): {run.stderr[-2000:]}"
        )
    for note in notes:
        log.info("sandbox: %s", note)

    failed: set[str] = set()
    outputs: dict[tuple[str, int, int], np.ndarray] = {}
    for rec in records:
        kind = rec.get("kind")
        if kind not in sources or kind in failed:
            continue
        filename = sources[kind][1]
        snap = rec.get("snapshot")
        at_state = f" (state {snap})" if isinstance(snap, int) and snap >= 0 else ""
        if rec.get("status") == "error":
            cls = ERROR_TYPES.get(rec.get("type"), FunctionRuntimeError)
            line = rec.get("line") if isinstance(rec.get("line"), int) else None
            reason = str(rec.get("reason"))
            if cls is Timeout:
                reason = f"time limit exceeded (wall {limits.wall_seconds:g} s, CPU {limits.cpu_seconds:g} s)"
            errors.append(cls(reason + at_state, line, filename))
            failed.add(kind)
            continue
        try:
            p, k = int(rec["pass"]), int(snap)
            shape = _EXPECTED_SHAPE[kind](snapshots[k])
            data = rec.get("data", b"")
            if rec.get("shape") != list(shape) or len(data) != 8 * math.prod(shape):
                raise ValueError(f"{len(data)} bytes for shape {rec.get('shape')}, expected {shape}")
            values = np.frombuffer(data, dtype="<f8").reshape(shape).astype(np.float64)
            outputs[(kind, p, k)] = _check_values(kind, values, line=def_lines[kind], filename=filename)
        except FunctionError as e:
            errors.append(type(e)(e.reason + at_state, e.line, e.filename))
            failed.add(kind)
        except (KeyError, ValueError, TypeError, IndexError) as e:
            errors.append(FunctionRuntimeError(f"the sandboxed process produced malformed output ({e})", None, filename))
            failed.add(kind)

    complete = {k for k in sources if all((k, p, s) in outputs for p in (0, 1) for s in range(len(snapshots)))}
    incomplete = [k for k in sources if k not in complete and k not in failed]
    if incomplete and not any(isinstance(e, Timeout) for e in errors):
        # the process ended early: blame the function that was running (the last "started" frame)
        culprit = running if running in incomplete else incomplete[0]
        errors.append(_abnormal_end(run, limits, sources[culprit][1]))
        failed.add(culprit)

    for kind in sorted(complete - failed):
        for k in range(len(snapshots)):
            first, second = outputs[(kind, 0, k)], outputs[(kind, 1, k)]
            if not np.array_equal(first, second):
                diff = float(np.max(np.abs(first - second)))
                errors.append(ContractViolation(
                    f"non-deterministic: {KIND_ENTRY[kind]} gave different outputs for the same state {k} "
                    f"(max difference {diff:g}); do not keep state between calls", def_lines[kind], sources[kind][1]))  # fmt: skip
                failed.add(kind)
                break

    stats = {k: _stats(k, [outputs[(k, 0, s)] for s in range(len(snapshots))], snapshots, records) for k in complete - failed}
    return CheckReport(
        ok=not errors,
        errors=errors,
        layers=_HOST_LAYERS + layers,
        policy_stats=stats.get("policy", {}),
        reward_stats=stats.get("reward", {}),
        notes=notes,
    )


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


def _abnormal_end(run: _ChildRun, limits: Limits, filename: str) -> FunctionError:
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
