"""The safe loader for LLM-generated functions (prior policy ``robot_policy`` and sparse reward ``compute_reward``).

Generated code is untrusted input. It is accepted only after layered checks (the design and its reasons:
docs/sandbox.md), one module each:

1. :mod:`.static`, the AST allow-list (:func:`validate_source`): precise, line-numbered errors that feed
   the LLM repair loop.
2. :mod:`.namespace`, the minimal namespace: the basic APIs of :mod:`lamarl.functions.api`, the constants,
   safe builtins and read-only facades named ``np``/``math``.
3. :mod:`.check` (:func:`check_functions`) runs every function on sampled states in the child of
   :mod:`.child`: a fresh ``python -I`` interpreter with a scrubbed environment in a fresh temp dir, killed
   with its process group at the wall-clock limit, that first installs the OS layers of :mod:`.oslayers`
   (rlimits, Landlock, seccomp-bpf). The parent checks every returned array, runs each function twice per
   state for determinism, and compares module-level state and default arguments before and after.

Layers 1-2 are defence in depth and feedback; layer 3 is the security boundary. Training runs validated
code in-process (:mod:`.inprocess`, :func:`compile_functions`) for speed, protected by layers 1-2 only, a
per-call wall-clock guard and the same output contract: run :func:`check_functions` on a candidate first.

The training path (this module, :mod:`.errors`, :mod:`.namespace`, :mod:`.static`, :mod:`.inprocess`)
imports no ctypes or subprocess: :func:`check_functions` and :class:`CheckReport` load :mod:`.check` on
first use.
"""

from __future__ import annotations

import importlib

from lamarl.functions.safety.errors import (
    ContractViolation,
    FunctionError,
    FunctionRuntimeError,
    Limits,
    ResourceLimit,
    SandboxUnavailable,
    Timeout,
    UnsafeCode,
)
from lamarl.functions.safety.inprocess import CompiledFunctions, compile_functions
from lamarl.functions.safety.static import AST_LOCK, validate_source

_LAZY = {"check_functions": "lamarl.functions.safety.check", "CheckReport": "lamarl.functions.safety.check"}

__all__ = [
    "AST_LOCK",
    "CheckReport",
    "CompiledFunctions",
    "ContractViolation",
    "FunctionError",
    "FunctionRuntimeError",
    "Limits",
    "ResourceLimit",
    "SandboxUnavailable",
    "Timeout",
    "UnsafeCode",
    "check_functions",
    "compile_functions",
    "validate_source",
]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
