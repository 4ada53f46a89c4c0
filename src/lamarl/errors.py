"""Typed, user-facing errors.

Every error a user can cause (bad shape, infeasible swarm, malformed bundle, ...) derives from
:class:`LamarlError`; the CLI prints it as one line and exits with code 2.
"""


class LamarlError(Exception):
    """Base class of every error caused by user input rather than by a bug."""


class ShapeError(LamarlError):
    """A shape cannot be loaded or discretised (missing file, not an image, empty, no full cell)."""


class InfeasibleShape(LamarlError):
    """The shape is too small for the swarm: ``4 n_robot r_avoid^2 > n_cell l_cell^2``."""


class ConfigError(LamarlError):
    """An option is out of range or conflicts with another."""
