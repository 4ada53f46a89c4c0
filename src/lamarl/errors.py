"""Typed, user-facing errors, and the checks that raise them before any work.

Every error a user can cause (bad shape, infeasible swarm, malformed bundle, an output path that cannot be
written, ...) derives from :class:`LamarlError`; the CLI prints it as one line and exits with code 2.
"""

import os
from pathlib import Path


class LamarlError(Exception):
    """Base class of every error caused by user input rather than by a bug."""


class ShapeError(LamarlError):
    """A shape cannot be loaded or discretised (missing file, not an image, empty, no full cell)."""


class ImageTooCoarse(ShapeError):
    """The shape's image has fewer pixels than the cells asked of it (cells too small, or the shape too large)."""


class InfeasibleShape(LamarlError):
    """The shape is too small for the swarm: ``4 n_robot r_avoid^2 > n_cell l_cell^2``."""


class ConfigError(LamarlError):
    """An option is out of range or conflicts with another."""


def check_output(path: str | Path, option: str, *, directory: bool = False) -> None:
    """Refuse an output path that cannot be written before the work that would write it, not after: a
    regular file on its way, a file where a directory goes (or the reverse), a folder that is not writable."""
    path = Path(path)
    if path.exists():
        if directory != path.is_dir():
            wrong, right = ("a file", "a directory") if directory else ("a directory", "a file")
            raise ConfigError(f"{option} {str(path)!r} is {wrong}, not {right}")
        if not os.access(path, os.W_OK):
            raise ConfigError(f"{option} {str(path)!r} is not writable")
        return
    parent = next(p for p in path.absolute().parents if p.exists())
    if not parent.is_dir():
        raise ConfigError(f"{option} {str(path)!r} cannot be created: {str(parent)!r} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {str(path)!r} cannot be created: {str(parent)!r} is not writable")


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception message (torch's run to many lines)."""
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)


def torch_load_problem(exc: BaseException) -> str:
    """A short reason for a failed ``torch.load(..., weights_only=True)``.

    torch's own message suggests ``weights_only=False``, which would let the file run code: never that."""
    import pickle

    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError) or "Weights only load failed" in text:
        return "not a torch file of plain tensors (damaged, or not written by lamarl)"
    if "PytorchStreamReader" in text or "zip archive" in text or isinstance(exc, EOFError):
        return "truncated or damaged archive"
    return f"{type(exc).__name__}: {first_line(exc)}"


def validation_message(exc: Exception, limit: int = 1) -> str:
    """``where: what`` for the first ``limit`` problems of a pydantic validation error, on one line
    (any other exception: its message)."""
    if not hasattr(exc, "errors"):
        return str(exc)
    parts = []
    for problem in exc.errors()[:limit]:
        where = ".".join(str(x) for x in problem["loc"]) or "(top level)"
        parts.append(f"{where}: {problem['msg']}")
    return "; ".join(parts)
