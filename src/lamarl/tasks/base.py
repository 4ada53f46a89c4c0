"""The task contract: what a batched swarm task offers controllers, learners, bundles and the evaluation.

A task runs ``E`` environments of ``N`` robots as one batch; every tensor is batch-first ``[E, N, ...]``.
Code that only *looks* at the state (controllers, function bundles, the judge, the metrics) reads
:class:`StateView` through ``task.state`` and never reaches into the task's attributes, so a task is free
to store its state as it likes. :class:`~lamarl.tasks.assembly.AssemblyTask` implements :class:`Task`;
``tests/test_task_contract.py`` checks every task and every controller against it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Protocol, runtime_checkable

import torch

EnvIndex = torch.Tensor | list[int] | None


@dataclass(frozen=True)
class Box:
    """A box of tensors (Gymnasium's ``spaces.Box``, without the dependency): shape, bounds, dtype.

    Shapes are batched (``[E, N, ...]``), like a vectorised Gymnasium environment's spaces.
    """

    shape: tuple[int, ...]
    low: float
    high: float
    dtype: torch.dtype = torch.float32

    def contains(self, x: torch.Tensor) -> bool:
        """True when ``x`` has this shape and dtype and every entry lies in ``[low, high]`` (NaN does not)."""
        if tuple(x.shape) != self.shape or x.dtype != self.dtype:
            return False
        return bool(((x >= self.low) & (x <= self.high)).all())


@dataclass(frozen=True)
class Perception:
    """What each robot senses in the current state (computed once per step, shared by obs, APIs, rewards).

    Shapes: E = n_envs, N = n_robots, K = n_hn, M = n_hc, C = cell slots (the largest shape's cell count).
    Two cell lists: ``obs_cell_*`` are the cells the observation lists, ``free_cell_*`` the *unoccupied*
    sensed cells the basic APIs hand out. They are the same tensors under the paper's layout; under the
    authors' layout a robot outside the shape observes occupied cells too, which the APIs must not report.
    """

    neighbor_ids: torch.Tensor  # [E, N, K] long, nearest first, -1 padded
    neighbor_mask: torch.Tensor  # [E, N, K] bool
    # robot pairs, P slots per robot: the pair matrix (pair_ids None, P = N, slot j is robot j, inf on the
    # diagonal) or, for large swarms, a neighbour list holding every robot within max(r_sense, 2 r_avoid)
    # (lamarl.sim.neighbours; ids nearest first, -1 and inf for a slot without a robot)
    pair_dist: torch.Tensor  # [E, N, P] robot-robot distances (m)
    pair_ids: torch.Tensor | None  # [E, N, P] long, or None for the pair matrix
    pair_reach: torch.Tensor  # [E] m: every robot this close is among the pairs (inf for the pair matrix)
    target_cell: torch.Tensor  # [E, N, 2] world position of the nearest cell (m)
    target_cell_id: torch.Tensor  # [E, N] long, that cell
    in_region: torch.Tensor  # [E, N] bool, nearest cell within half a cell diagonal
    occupied: torch.Tensor  # [E, C] bool, some robot within r_avoid of the cell
    obs_cell_ids: torch.Tensor  # [E, N, M] long, sensed cells listed in the observation, -1 padded
    obs_cell_mask: torch.Tensor  # [E, N, M] bool
    obs_cell_pos: torch.Tensor  # [E, N, M, 2] world positions of those cells (m, 0 where padded)
    free_cell_ids: torch.Tensor  # [E, N, M] long, unoccupied sensed cells, -1 padded
    free_cell_mask: torch.Tensor  # [E, N, M] bool
    free_cell_pos: torch.Tensor  # [E, N, M, 2] world positions of those cells (m, 0 where padded)
    collisions: torch.Tensor  # [E, N] bool, another robot closer than 2 r_avoid
    n_collision_pairs: torch.Tensor  # [E] long, robot pairs closer than 2 r_avoid
    # the cells each robot was tested against, W slots: every cell within r_sense is among them (grid
    # sensing: a window of the shape's lattice; dense: every cell), so a controller summing over the cells
    # a robot senses can sum over these instead of over all C
    cell_window_ids: torch.Tensor  # [E, N, W] long, ascending, -1 for a slot without a cell
    # computes cell_window_dist: the compiled dense sensing makes its decisions without storing the [E, N, C]
    # distances (writing them was a third of a step at 1024 envs), and computes them when a controller asks
    window_distances: Callable[[], torch.Tensor]

    @cached_property
    def cell_window_dist(self) -> torch.Tensor:
        """``[E, N, W]`` distance (m) to the ``cell_window_ids`` cells, inf for a slot without one; computed
        on first read, for the state this perception was made of."""
        return self.window_distances()

    def tensors(self) -> dict[str, torch.Tensor | None]:
        """Every field by name, ``cell_window_dist`` (computed) in place of the function that computes it."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "window_distances"}
        return {**out, "cell_window_dist": self.cell_window_dist}


@dataclass(frozen=True)
class StateView:
    """A read-only view of a task's current state: all a controller, a bundle or a metric may read.

    The tensors are the task's own, not copies (taking a view costs nothing): **never write them**; the
    contract test checks that no controller does (their version counters must not move). A view describes
    the state when it was taken: take a fresh one after ``reset``, ``step`` or ``set_target``.
    Shapes: E envs, N robots, C cell slots (padded to the largest shape, see ``cell_valid``).
    """

    position: torch.Tensor  # [E, N, 2] m
    velocity: torch.Tensor  # [E, N, 2] m/s
    cells: torch.Tensor  # [E, C, 2] world positions of the target cells (m)
    cell_valid: torch.Tensor  # [E, C] bool, False for padding
    l_cell: torch.Tensor  # [E] cell side (m)
    shape_index: torch.Tensor  # [E] long, index of the target shape
    elapsed: torch.Tensor  # [E] long, steps since the env's reset
    perception: Perception
    r_avoid: float  # collision radius (m): a collision is closer than 2 r_avoid
    r_sense: float  # sensing radius (m)
    function_r_avoid: float  # the r_avoid the generated functions are given (m)
    v_max: float  # per-component velocity limit (m/s)
    reward_r_avoid: float | None = None  # the r_avoid the generated reward is given (m); None: function_r_avoid

    @property
    def n_envs(self) -> int:
        return int(self.position.shape[0])

    @property
    def n_robots(self) -> int:
        return int(self.position.shape[1])

    @property
    def device(self) -> torch.device:
        return self.position.device


@runtime_checkable
class Task(Protocol):
    """What a batched swarm task implements (the Gymnasium vector-environment calls, batch-first).

    ``generator`` is the task's one random stream: every draw of the task, and of a controller that acts
    at random, comes from it, so one seed fixes a whole run.
    """

    n_envs: int
    device: torch.device
    generator: torch.Generator
    metadata: dict
    perception: Perception

    @property
    def observation_space(self) -> Box:
        """``[E, N, obs_dim]`` float32."""
        ...

    @property
    def action_space(self) -> Box:
        """``[E, N, 2]`` float32 forces in [-1, 1] (N)."""
        ...

    @property
    def state(self) -> StateView: ...

    def reset(self, *, seed: int | None = None, env_index: EnvIndex = None) -> tuple[torch.Tensor, dict]:
        """Re-draw all envs (or those in ``env_index``: indices or a ``[E]`` bool mask); returns (obs, info)."""
        ...

    def step(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """Apply ``action`` ``[E, N, 2]``; returns (obs, reward ``[E, N]``, terminated ``[E]``, truncated
        ``[E]``, info)."""
        ...

    def observation(self) -> torch.Tensor:
        """``[E, N, obs_dim]`` observations of the current state."""
        ...
