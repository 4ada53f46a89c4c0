"""Compiled CPU loops (numba) for the few places where eager torch makes dozens of passes over small
tensors: the physics step (:mod:`lamarl.sim.physics_kernel`), cell sensing
(:mod:`lamarl.tasks.sensing_kernel`), the observation (:mod:`lamarl.tasks.observation_kernel`), neighbour
lists, the pair matrix and its nearest partners (:mod:`lamarl.sim.neighbours_kernel`) and Mean-shift's exploration sums
(:mod:`lamarl.controllers.meanshift_kernel`). Callers reach a kernel through :func:`kernel`, which gives
None where numba does not import, so that their torch code serves.
"""

from __future__ import annotations

import functools
import importlib


def jit(function):
    """Compiled, cached on disk where numba finds a writable place (next to the module, ~/.cache, or
    NUMBA_CACHE_DIR); compiled in memory where it finds none (a read-only install without a home)."""
    import numba

    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(nogil=True)(function)


@functools.cache
def kernel(module: str, name: str):
    """``module.name``, a compiled kernel, or None where its module fails to import (numba missing, or
    failing to set up on this platform)."""
    try:
        return getattr(importlib.import_module(module), name)
    except Exception:
        return None
