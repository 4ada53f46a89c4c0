"""Compiled CPU loops (numba) for the few places where eager torch makes dozens of passes over small
tensors: cell sensing (:mod:`lamarl.tasks.sensing_kernel`) and neighbour lists
(:mod:`lamarl.sim.neighbours_kernel`). Importing this module imports numba; callers import it lazily and
fall back to their torch code when it fails.
"""

from __future__ import annotations

import numba


def jit(function):
    """Compiled, cached on disk where numba finds a writable place (next to the module, ~/.cache, or
    NUMBA_CACHE_DIR); compiled in memory where it finds none (a read-only install without a home)."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(nogil=True)(function)
