"""The swarm shape-assembly task (the paper's benchmark) on top of :mod:`lamarl.sim`.

Description:
    ``n_robots`` disk robots must spread uniformly over a target shape discretised into cells, with local
    sensing only. Many environments run at once as one batch; every tensor is ``[n_envs, n_robots, ...]``.

Radius convention (the paper's): ``r_avoid`` is a radius. Two robots collide when closer than
``2 * r_avoid``; a cell is occupied when a robot is within ``r_avoid`` of its centre. The authors' code
calls the collision *distance* ``r_avoid`` (0.26) and occupies cells within ``r_avoid / 2``: their
``r_avoid`` is twice ours (docs/authors_code.md#shapes-and-r_avoid). ``r_sense`` means the same in both.

Action Space:
    ``[n_envs, n_robots, 2]`` active force in ``[-1, 1]^2`` newtons (clipped by the task).

Observation Space (``obs_layout="paper"``, 6 + 4 n_hn + 2 n_hc = 190 numbers):
    own position and velocity (4, absolute); for the ``n_hn`` nearest neighbours within ``r_sense``, their
    position and velocity relative to the robot (4 each, nearest first); the target cell relative to the
    robot (2: the nearest cell when outside the shape, zero inside); the positions relative to the robot of
    up to ``n_hc`` *unoccupied* cells within ``r_sense`` (2 each, a seeded random subset when more);
    missing entries are zero.
    ``obs_layout="official"`` (192) follows the authors' code (docs/authors_code.md#observation): it adds the target's
    relative velocity (``-v`` outside, 0 inside) after the target position, lists every sensed cell while
    the robot is outside the shape (unoccupied cells only once inside), and picks ``n_hc`` cells at evenly
    spaced ranks of the cell-index order instead of at random. What the basic APIs and
    ``info["unoccupied_cell_ids"]`` report as unoccupied cells is unoccupied in both layouts (the same pick
    rule over the unoccupied sensed cells only), so there the two lists differ for a robot outside.

State:
    ``task.state`` is a read-only :class:`~lamarl.tasks.base.StateView` (positions, velocities, cells,
    perception); controllers, bundles and metrics read it (the contract of :mod:`lamarl.tasks.base`).

Rewards:
    The task has no reward of its own: ``reward_fn(task) -> [n_envs, n_robots]`` (a function bundle, a
    reward model) is evaluated on the state after each step. Without one the reward is zero.

Starting State (``reset``):
    a random shape of ``shapes`` per environment, rotated by U(-pi, pi) and shifted by up to
    ``offset_range`` (less when the shape would leave the arena); robots uniform over the arena or in a
    2 m square around a random point (each with probability 1/2, ``init_mode="mixed"``), velocities
    U(-init_speed, init_speed) per component (docs/authors_code.md#reset). ``init_mode="line"`` is the start of
    the paper's real-robot experiment: the robots at rest on a horizontal line through a random point, 2.4
    r_avoid apart.

Episode End:
    never terminated; truncated after ``max_steps`` steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import fields
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, field_validator, model_validator

from lamarl.device import resolve_device
from lamarl.errors import ConfigError, ImageTooCoarse
from lamarl.jit import kernel
from lamarl.shapes import LETTERS, Region, Scaling, get_shape, resolvable_area
from lamarl.sim.neighbours import (
    neighbours_in_list,
    neighbours_in_pair_matrix,
    pair_distances,
    use_list,
    within_radius,
)
from lamarl.sim.physics import PhysicsConfig, integrate
from lamarl.tasks.base import Box, EnvIndex, Perception, StateView
from lamarl.tasks.sensing import (
    CellLattice,
    CellSensing,
    SensingRule,
    merge_window_distances,
    random_keys,
    sense_dense,
    sense_grid,
    to_world,
)

ObsLayout = Literal["paper", "official"]
#: how cells are sensed (AssemblyTask's ``sensing``)
SENSING = ("auto", "grid", "dense", "kernel", "grid-kernel")
InitMode = Literal["mixed", "arena", "cluster", "line"]


#: the default swarm, whose density every other swarm keeps unless sizes are given: 30 robots at
#: r_avoid 0.1 m on 1.6 m^2 shapes (cells of 0.056 m, walls at +-2.4 m, bodies of 0.035 m)
REFERENCE_ROBOTS, REFERENCE_R_AVOID, REFERENCE_AREA = 30, 0.1, 1.6
#: named settings: the paper's simulation and its real robots. The paper's real robots (Section V: 8 robots,
#: "r_avoid = 0.5 m and r_sense = 0.9 m", everything else as in simulation) changed the authors' code's
#: parameters, where r_avoid is a collision *distance* (0.26 m in their simulation, docs/authors_code.md);
#: in lamarl's radius convention that is r_avoid = 0.25 m. Read as a radius, 0.5 m would put the collision
#: distance (1 m) beyond the sensing radius, and no local policy could avoid it. Sizes follow the density rule.
SETTINGS: dict[str, dict] = {
    "simulation": {"n_robots": 30, "r_avoid": 0.1, "r_sense": 0.4},
    "real-robots": {"n_robots": 8, "r_avoid": 0.25, "r_sense": 0.9},
}


class AssemblyConfig(BaseModel):
    """Configuration of the shape-assembly task; defaults are the paper's.

    Sizes left unset scale with the swarm so that its density stays the default's: the shape's area with
    ``n_robots * r_avoid^2`` (1.6 m^2 for 30 robots at 0.1 m), the lengths of the arena, the pose offset and
    the start with its square root, the cell side and the robot body with ``r_avoid``. A size given
    explicitly is kept (and the feasibility check still applies)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_robots: int = Field(30, ge=1, description="swarm size n_robot")
    r_avoid: float = Field(0.1, gt=0, description="collision radius r_avoid (m), paper convention")
    r_sense: float = Field(0.4, gt=0, description="sensing radius r_sense (m)")
    function_r_avoid: float | None = Field(
        None,
        gt=0,
        description="r_avoid the generated functions are given (m); None: r_avoid. A value above "
        "r_avoid is a safety margin: their repulsion and collision test act before a collision is counted",
    )
    reward_r_avoid: float | None = Field(
        None,
        gt=0,
        description="r_avoid the generated reward alone is given (m); None: the functions' r_avoid. Lets the "
        "prior keep a safety margin while the reward tests collisions at another distance",
    )
    n_hn: int = Field(6, ge=0, description="neighbours in the observation n_hn")
    n_hc: int = Field(80, ge=0, description="cells in the observation n_hc")
    obs_layout: ObsLayout = "paper"
    shapes: tuple[str, ...] = Field(LETTERS, min_length=1, description="target shapes (names or image paths)")
    scaling: Scaling = "area"
    area: float | None = Field(
        None, gt=0, description="shape cell area (m^2) when scaling='area'; unset: 1.6 x (n/30) x (r_avoid/0.1)^2"
    )
    areas: tuple[PositiveFloat, ...] | None = Field(
        None,
        min_length=1,
        description="a density curriculum for training (scaling='area'): each reset draws the env's shape from "
        "every shape at every one of these areas (m^2); None: area alone. Evaluations of a trained policy use area",
    )
    height: float = Field(2.2, gt=0, description="shape height (m) when scaling='height'")
    cell_size: float | None = Field(None, gt=0, description="approximate cell side l_cell (m); unset: 0.56 r_avoid")
    randomize_pose: bool = Field(True, description="random rotation and offset at reset")
    offset_range: float | None = Field(
        None, ge=0, description="max shape-centre offset per axis (m); unset: 1.4 m at the default density"
    )
    init_mode: InitMode = "mixed"
    init_speed: float = Field(0.5, ge=0, description="initial velocity U(-s, s) per component (m/s)")
    max_steps: int | None = Field(200, ge=1, description="truncate after this many steps (None: never)")
    switch_every: int | None = Field(None, ge=1, description="sequential mode: next shape every K steps")
    check_feasible: bool = Field(True, description="refuse shapes violating 4 n r^2 <= n_cell l_cell^2")
    physics: PhysicsConfig = PhysicsConfig()

    @field_validator("shapes", mode="before")
    @classmethod
    def _tuple(cls, v):
        return (v,) if isinstance(v, str) else tuple(v)

    @model_validator(mode="after")
    def _scale_with_swarm(self) -> AssemblyConfig:
        """Fill the unset sizes from the density rule (see the class docstring); a no-op at the defaults."""
        if self.areas is not None and self.scaling != "area":
            raise ValueError(f"areas needs scaling='area', got scaling={self.scaling!r}")
        robot = self.r_avoid / REFERENCE_R_AVOID
        # below 3 robots a letter at the default density is too thin for a single full cell: keep 3's size
        length = math.sqrt(max(self.n_robots, 3) / REFERENCE_ROBOTS) * robot
        fill = {}
        if self.area is None:
            fill["area"] = REFERENCE_AREA * length**2
        if self.cell_size is None:
            fill["cell_size"] = 0.056 * robot
        if self.offset_range is None:
            fill["offset_range"] = 1.4 * length
        given = self.physics.model_fields_set
        physics = {}
        if "arena_half" not in given:
            physics["arena_half"] = 2.4 * length
        if "body_radius" not in given:
            physics["body_radius"] = 0.035 * robot
        if physics and any(getattr(self.physics, k) != v for k, v in physics.items()):
            fill["physics"] = self.physics.model_copy(update=physics)
        for name, value in fill.items():  # a frozen model: set once, here, while it is being built
            object.__setattr__(self, name, value)
        return self

    def with_swarm(self, **changes) -> AssemblyConfig:
        """This config with ``changes`` (e.g. ``n_robots``, ``r_avoid``, ``r_sense``) and every size derived
        again from the density rule (a policy trained at the default density, run with another swarm). A
        training curriculum's ``areas`` is dropped."""
        data = self.model_dump()
        for size in ("area", "areas", "cell_size", "offset_range"):
            data.pop(size)
        for margin in ("function_r_avoid", "reward_r_avoid"):  # a safety margin keeps its ratio to r_avoid
            if getattr(self, margin) is not None:
                data[margin] = getattr(self, margin) * changes.get("r_avoid", self.r_avoid) / self.r_avoid
        data["physics"] = {k: v for k, v in data["physics"].items() if k not in ("arena_half", "body_radius")}
        return AssemblyConfig.model_validate({**data, **changes})

    def check_shapes(self, names) -> None:
        """Load every shape at this config's size and check it fits the swarm, before any work starts (so an
        infeasible or malformed shape is one clear error, not a failure midway)."""
        for region in self.regions(names):
            if self.check_feasible:
                region.check_feasible(self.n_robots, self.r_avoid)

    def regions(self, names, area: float | None = None) -> list[Region]:
        """The shapes ``names`` discretised at this config's size (``area``: another, a curriculum's). A swarm
        whose density-rule area is more than a shape's image resolves is told the largest swarm that fits."""
        try:
            return [
                get_shape(n, scaling=self.scaling, area=area or self.area, height=self.height, cell_size=self.cell_size)
                for n in names
            ]
        except ImageTooCoarse:
            if area is not None or self.scaling != "area" or not math.isclose(self.area, self.with_swarm().area):
                raise  # a size the user chose: the shape's own message says what its image resolves
            raise ImageTooCoarse(self._swarm_too_large(names)) from None

    def _swarm_too_large(self, names) -> str:
        """What limit a swarm hit that the density rule makes larger than the shapes' images resolve."""
        largest = min(resolvable_area(n, self.cell_size) for n in names)
        # the rule's area grows with the swarm (a swarm below 3 has 3's: then none fits, and so it reads)
        fits = math.floor(largest / (self.area / self.n_robots))
        most = f"at most {fits} robots fit" if fits >= 3 else "no swarm fits"
        return (
            f"{self.n_robots} robots are too many for the shapes' images: the density rule makes each shape "
            f"{self.area:.4g} m^2 in cells of {self.cell_size:.3g} m (about {self.area / self.cell_size**2:,.0f} "
            f"cells), and their images resolve at most {largest:.4g} m^2 at that cell size; {most} at "
            f"r_avoid={self.r_avoid:g} m with these cells (larger cells allow more)"
        )

    @property
    def functions_r_avoid(self) -> float:
        """The ``r_avoid`` constant of the basic APIs: the generated prior's, and the reward's unless
        ``reward_r_avoid`` is set."""
        return self.r_avoid if self.function_r_avoid is None else self.function_r_avoid

    @property
    def rewards_r_avoid(self) -> float:
        """The ``r_avoid`` constant the generated reward sees (the functions' unless ``reward_r_avoid`` is set)."""
        return self.functions_r_avoid if self.reward_r_avoid is None else self.reward_r_avoid

    @property
    def obs_dim(self) -> int:
        extra = 2 if self.obs_layout == "official" else 0
        return 6 + 4 * self.n_hn + 2 * self.n_hc + extra

    def observation_ranges(self) -> list[float]:
        """Each observation component's physical range, in the observation's order: the arena half-width for
        the position, ``r_sense`` for offsets to neighbours and cells, ``v_max`` for velocities (twice that
        for relative ones), the arena's width for the offset to the target cell. A learner that divides by
        them sees numbers of order 1 (``lamarl train --set obs_norm=true``)."""
        half, v, r = self.physics.arena_half, self.physics.v_max, self.r_sense
        ranges = [half, half, v, v] + [r, r, 2 * v, 2 * v] * self.n_hn + [2 * half, 2 * half]
        if self.obs_layout == "official":
            ranges += [v, v]
        return ranges + [r, r] * self.n_hc


def _as_index(env_index: EnvIndex, n_envs: int, device: torch.device) -> torch.Tensor:
    """None -> all envs; a bool mask or a list/tensor of indices -> long index tensor."""
    if env_index is None:
        return torch.arange(n_envs, device=device)
    idx = torch.as_tensor(env_index, device=device)
    if idx.dtype == torch.bool:
        if idx.shape != (n_envs,):
            raise ConfigError(f"env mask has shape {tuple(idx.shape)}, expected ({n_envs},)")
        return idx.nonzero().flatten()
    idx = idx.long().flatten()
    if idx.numel() and (idx.min() < 0 or idx.max() >= n_envs):
        raise ConfigError(f"env index out of range 0..{n_envs - 1}: {idx.tolist()}")
    return idx


def _same_state(a: tuple, b: tuple) -> bool:
    """Two observation keys (perception, pos, its version, vel, its version): the same objects, unchanged."""
    return all(x is y if isinstance(x, (torch.Tensor, Perception)) else x == y for x, y in zip(a, b))


class AssemblyTask:
    """Batched shape assembly, a :class:`~lamarl.tasks.base.Task`: ``reset(seed=..., env_index=...)``, ``step(action)``.

    One ``torch.Generator`` (on the task's device) drives every random draw; ``reset(seed=s)`` reseeds it.
    ``sensing`` picks how cells are sensed (:mod:`lamarl.tasks.sensing`): ``"grid"``, a window of the shape's
    lattice around each robot, ``"dense"``, every robot against every cell, or ``"kernel"`` and
    ``"grid-kernel"``, the same as compiled CPU loops (:mod:`lamarl.tasks.sensing_kernel`, numba). All give
    the same numbers. ``"auto"`` (the default) is grid where grid is faster (shapes of more than four
    windows of cells: larger swarms than the default 30 robots), else dense; compiled on CPU where numba
    imports. Grid cannot serve cells set by :meth:`set_cells` or ``r_avoid > r_sense``; those are sensed
    densely (compiled where the grid was). ``pairs`` picks how robot pairs are found
    (:mod:`lamarl.sim.neighbours`): ``"dense"``, the pair matrix, or ``"list"``, a neighbour list of the
    robots within ``max(r_sense, 2 r_avoid)``; ``"auto"`` (the default) lists from 300 robots on.
    """

    def __init__(
        self,
        config: AssemblyConfig | None = None,
        n_envs: int = 1,
        device: str | torch.device = "cpu",
        reward_fn: Callable[[AssemblyTask], torch.Tensor] | None = None,
        sensing: Literal["auto", "grid", "dense", "kernel", "grid-kernel"] = "auto",
        pairs: Literal["auto", "dense", "list"] = "auto",
    ) -> None:
        self.config = config or AssemblyConfig()
        if n_envs < 1:
            raise ConfigError(f"n_envs must be >= 1, got {n_envs}")
        self.n_envs = n_envs
        self.device = resolve_device(device)
        self.reward_fn = reward_fn
        cfg = self.config
        self.regions: list[Region] = [  # with a curriculum, every shape at each of its areas in turn
            region for area in (cfg.areas or (None,)) for region in cfg.regions(cfg.shapes, area)
        ]
        if cfg.check_feasible:
            for region in self.regions:
                region.check_feasible(cfg.n_robots, cfg.r_avoid)
        c_max = max(r.n_cell for r in self.regions)
        n_shapes = len(self.regions)
        self._bank_cells = torch.zeros(n_shapes, c_max, 2, dtype=torch.float32)
        self._bank_mask = torch.zeros(n_shapes, c_max, dtype=torch.bool)
        for s, region in enumerate(self.regions):
            self._bank_cells[s, : region.n_cell] = torch.as_tensor(region.cells, dtype=torch.float32)
            self._bank_mask[s, : region.n_cell] = True
        self._bank_cells = self._bank_cells.to(self.device)
        self._bank_mask = self._bank_mask.to(self.device)
        self._bank_l_cell = torch.tensor([r.l_cell for r in self.regions], dtype=torch.float32, device=self.device)
        half = cfg.physics.arena_half
        self._bank_offset = torch.tensor(
            [max(0.0, min(cfg.offset_range, half - r.radius - 0.05)) for r in self.regions], device=self.device
        )
        if sensing not in SENSING:
            raise ConfigError(f"sensing must be one of {', '.join(map(repr, SENSING))}, got {sensing!r}")
        if pairs not in ("auto", "dense", "list"):
            raise ConfigError(f"pairs must be 'auto', 'dense' or 'list', got {pairs!r}")
        self.pairs = "list" if use_list(cfg.n_robots, pairs) else "dense"
        self.lattice = (
            CellLattice(self.regions, cfg.r_sense, cfg.r_avoid, self.device)
            if sensing in ("auto", "grid", "grid-kernel") and cfg.r_avoid <= cfg.r_sense
            else None
        )
        self._sense_dense = self._compiled_or(sensing, ("kernel", "grid-kernel"), sense_dense, "sense_kernel")
        self._sense_grid = self._compiled_or(sensing, ("grid-kernel",), sense_grid, "sense_grid_kernel")
        if (
            sensing == "auto"
            and self.lattice is not None
            and 4 * self.lattice.offsets.numel() > max(r.n_cell for r in self.regions)
        ):
            # a window not much smaller than the shapes: testing every cell is as fast (30 robots: 484 cells
            # against 185 slots; compiled, dense 1.3x faster at one env, even at 1024 envs; 1000 robots: grid
            # 4-8x; benchmarks/bench_sim.py --sections sensing)
            self.lattice = None
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(0)
        E, N = n_envs, cfg.n_robots
        f32 = dict(dtype=torch.float32, device=self.device)
        self._observation_cache: tuple | None = None
        self.pos = torch.zeros(E, N, 2, **f32)
        self.vel = torch.zeros(E, N, 2, **f32)
        self.shape_index = torch.zeros(E, dtype=torch.long, device=self.device)
        self.rotation = torch.zeros(E, **f32)
        self.offset = torch.zeros(E, 2, **f32)
        self.elapsed = torch.zeros(E, dtype=torch.long, device=self.device)
        self.cells = torch.zeros(E, c_max, 2, **f32)
        self.cell_valid = torch.zeros(E, c_max, dtype=torch.bool, device=self.device)
        self.l_cell = torch.zeros(E, **f32)
        if self.lattice is not None:  # world positions of every lattice point, for grid sensing
            self.grid_world = torch.zeros(E, self.lattice.height * self.lattice.width, 2, **f32)
        self.perception: Perception | None = None
        #: ``[E, N]`` bool or None: robots that stay where they are, whatever the forces (a dead robot,
        #: :mod:`lamarl.faults`); the others still collide with them
        self.immobile: torch.Tensor | None = None
        self.metadata = {"name": "assembly", "obs_layout": cfg.obs_layout, "dt": cfg.physics.dt}

    # ------------------------------------------------------------------ the contract's read-only side
    @property
    def state(self) -> StateView:
        """The current state, read-only (the task's own tensors: see :class:`~lamarl.tasks.base.StateView`)."""
        cfg = self.config
        return StateView(
            position=self.pos,
            velocity=self.vel,
            cells=self.cells,
            cell_valid=self.cell_valid,
            l_cell=self.l_cell,
            shape_index=self.shape_index,
            elapsed=self.elapsed,
            perception=self.perception,
            r_avoid=cfg.r_avoid,
            r_sense=cfg.r_sense,
            function_r_avoid=cfg.functions_r_avoid,
            reward_r_avoid=cfg.rewards_r_avoid,
            v_max=cfg.physics.v_max,
        )

    @property
    def observation_space(self) -> Box:
        """``[E, N, obs_dim]`` float32, unbounded (absolute positions, relative offsets in m, velocities in m/s)."""
        return Box((self.n_envs, self.config.n_robots, self.config.obs_dim), -math.inf, math.inf)

    @property
    def action_space(self) -> Box:
        """``[E, N, 2]`` float32 forces (N) in [-1, 1]; ``step`` clips larger ones."""
        return Box((self.n_envs, self.config.n_robots, 2), -1.0, 1.0)

    # ------------------------------------------------------------------ randomness helpers
    def _uniform(self, shape: tuple[int, ...], low: float | torch.Tensor, high: float | torch.Tensor) -> torch.Tensor:
        u = torch.rand(shape, generator=self.generator, device=self.device)
        return low + (high - low) * u

    # ------------------------------------------------------------------ target placement
    def region_index(self, shape: int, area: float | None = None) -> int:
        """The index in ``regions`` of ``shapes[shape]`` at ``area``, one of the curriculum's areas (default:
        the first; without a curriculum, the task's area)."""
        areas = list(self.config.areas or (self.config.area,))
        area = areas[0] if area is None else area
        if area not in areas:
            raise ConfigError(f"area must be one of the task's areas {areas}, got {area!r}")
        return areas.index(area) * len(self.config.shapes) + shape

    def set_target(
        self,
        shape_index: int | torch.Tensor,
        rotation: float | torch.Tensor = 0.0,
        offset: tuple[float, float] | torch.Tensor = (0.0, 0.0),
        env_index: EnvIndex = None,
    ) -> None:
        """Place shape ``regions[shape_index]`` (``shapes[shape_index]`` without a curriculum) with the given
        pose (radians, metres) in some envs, and perceive it there (the other envs keep their perception)."""
        self._place_target(shape_index, rotation, offset, _as_index(env_index, self.n_envs, self.device))
        self._refresh(env_index)

    def _place_target(self, shape_index, rotation, offset, idx: torch.Tensor) -> None:
        """``set_target`` without perceiving: reset and step perceive once the robots have moved too."""
        n = idx.numel()
        s = torch.as_tensor(shape_index, device=self.device).long().expand(n)
        if s.numel() and (s.min() < 0 or s.max() >= len(self.regions)):
            raise ConfigError(f"shape index out of range 0..{len(self.regions) - 1}")
        rot = torch.as_tensor(rotation, dtype=torch.float32, device=self.device).expand(n)
        off = torch.as_tensor(offset, dtype=torch.float32, device=self.device).expand(n, 2)
        self.shape_index[idx] = s
        self.rotation[idx] = rot
        self.offset[idx] = off
        c, si = torch.cos(rot), torch.sin(rot)
        c_max = self._bank_cells.shape[1]
        if self.cells.shape[1] < c_max:  # set_cells left fewer cell slots than the shapes need
            grow = c_max - self.cells.shape[1]
            self.cells = torch.cat([self.cells, self.cells.new_zeros(self.n_envs, grow, 2)], 1)
            self.cell_valid = torch.cat([self.cell_valid, self.cell_valid.new_zeros(self.n_envs, grow)], 1)
        self.cells[idx, :c_max] = to_world(self._bank_cells[s], c, si, off)
        self.cell_valid[idx] = False
        self.cell_valid[idx, :c_max] = self._bank_mask[s]
        self.l_cell[idx] = self._bank_l_cell[s]
        if self.lattice is not None:
            self.grid_world[idx] = self.lattice.world(s, c, si, off)

    def set_cells(self, cells: torch.Tensor, l_cell: float | torch.Tensor, cell_valid: torch.Tensor | None = None):
        """Make any cells ``[n_envs, C, 2]`` (world frame, m) the target, with cell side ``l_cell`` (one value
        or one per env), and perceive them. They need not be a lattice: the task senses cells densely from
        now on, the configured shapes too once a reset places them again."""
        cells = torch.as_tensor(cells, dtype=torch.float32, device=self.device)
        if cells.ndim != 3 or cells.shape[0] != self.n_envs or cells.shape[2] != 2 or cells.shape[1] == 0:
            raise ConfigError(f"cells must be [n_envs={self.n_envs}, C >= 1, 2], got {tuple(cells.shape)}")
        valid = torch.ones(cells.shape[:2], dtype=torch.bool) if cell_valid is None else torch.as_tensor(cell_valid)
        if tuple(valid.shape) != tuple(cells.shape[:2]):
            raise ConfigError(f"cell_valid must be {tuple(cells.shape[:2])}, got {tuple(valid.shape)}")
        side = torch.as_tensor(l_cell, dtype=torch.float32, device=self.device).reshape(-1)
        if side.numel() not in (1, self.n_envs) or not bool((side > 0).all()):
            raise ConfigError(f"l_cell must be one positive value or {self.n_envs}, got {side.tolist()}")
        self.cells, self.cell_valid = cells.clone(), valid.to(device=self.device, dtype=torch.bool).clone()
        self.l_cell = side.expand(self.n_envs).clone()
        self.lattice = None
        self.perception = self.perceive()

    def _compiled_or(self, sensing: str, asks: tuple[str, ...], torch_impl, name: str) -> Callable[..., CellSensing]:
        """``name`` of :mod:`lamarl.tasks.sensing_kernel` where ``sensing`` asks for it (one of ``asks``) or
        is ``auto`` on CPU and numba imports; else ``torch_impl``."""
        if not (sensing in asks or (sensing == "auto" and self.device.type == "cpu")):
            return torch_impl
        if self.device.type != "cpu":
            raise ConfigError(f"sensing={sensing!r} runs on the CPU; this task is on {self.device}")
        compiled = kernel("lamarl.tasks.sensing_kernel", name)
        if compiled is None and sensing != "auto":
            raise ConfigError(f"sensing={sensing!r} needs numba, which does not import; use sensing='dense' or 'grid'")
        return compiled or torch_impl

    # ------------------------------------------------------------------ reset / step
    def reset(self, *, seed: int | None = None, env_index: EnvIndex = None) -> tuple[torch.Tensor, dict]:
        """Randomise shape, pose, positions and velocities of all envs (or those in ``env_index``)."""
        if seed is not None:
            self.generator.manual_seed(int(seed))
        cfg = self.config
        idx = _as_index(env_index, self.n_envs, self.device)
        n, N = idx.numel(), cfg.n_robots
        half = cfg.physics.arena_half
        s = torch.randint(len(self.regions), (n,), generator=self.generator, device=self.device)
        if cfg.randomize_pose:
            rot = self._uniform((n,), -math.pi, math.pi)
            reach = self._bank_offset[s][:, None]
            off = self._uniform((n, 2), -reach, reach)
        else:
            rot = torch.zeros(n, device=self.device)
            off = torch.zeros(n, 2, device=self.device)
        self._place_target(s, rot, off, idx)
        inner = half - cfg.physics.body_radius
        arena = self._uniform((n, N, 2), -inner, inner)
        scale = half / 2.4  # the start scales with the arena: a 2 m square in the default 4.8 m one
        reach = min(1.4 * scale, half - 1.0 * scale)
        centre = self._uniform((n, 1, 2), -reach, reach)
        cluster = (centre + self._uniform((n, N, 2), -scale, scale)).clamp(-inner, inner)
        if cfg.init_mode == "arena":
            use_arena = torch.ones(n, 1, 1, dtype=torch.bool, device=self.device)
        elif cfg.init_mode == "cluster":
            use_arena = torch.zeros(n, 1, 1, dtype=torch.bool, device=self.device)
        else:
            use_arena = self._uniform((n, 1, 1), 0.0, 1.0) < 0.5
        if cfg.init_mode == "line":
            spacing = 2.4 * cfg.r_avoid
            along = (torch.arange(N, device=self.device, dtype=torch.float32) - (N - 1) / 2) * spacing
            room = max(inner - (N - 1) / 2 * spacing, 0.0)
            x = along.unsqueeze(0) + self._uniform((n, 1), -room, room)
            y = self._uniform((n, 1), -reach, reach).expand(n, N)
            self.pos[idx] = torch.stack([x, y], -1).clamp(-inner, inner)
            self.vel[idx] = 0.0
        else:
            self.pos[idx] = torch.where(use_arena, arena, cluster)
            self.vel[idx] = self._uniform((n, N, 2), -cfg.init_speed, cfg.init_speed)
        self.elapsed[idx] = 0
        if self.immobile is not None:  # a reset env starts with every robot alive
            self.immobile = self.immobile.clone()
            self.immobile[idx] = False
        self._refresh(env_index)
        return self.observation(), self._info()

    def _refresh(self, env_index: EnvIndex) -> None:
        """Perceive again in the envs of ``env_index`` (all: None); the others keep their perception (and
        their random cell subsets) untouched."""
        fresh = self.perceive()
        # robot pairs are a function of the positions alone (a list's width changes with them): taken whole
        whole = ("pair_dist", "pair_ids", "pair_reach")
        same_slots = self.perception is not None and all(
            getattr(fresh, f.name).shape == getattr(self.perception, f.name).shape
            for f in fields(Perception)
            if f.name not in (*whole, "window_distances")
        )  # cell_window_dist has cell_window_ids' shape
        if env_index is None or not same_slots:  # all envs; also when set_cells changed the cell slots
            self.perception = fresh
            return
        idx = _as_index(env_index, self.n_envs, self.device)
        merged = {}
        for f in fields(Perception):
            name = f.name
            kept, new = getattr(self.perception, name), getattr(fresh, name)
            if name in whole:
                merged[name] = new
            elif name == "window_distances":  # computed when read, where they were not yet
                merged[name] = merge_window_distances(kept, new, idx)
            else:
                if 0 in kept.stride():  # a broadcast view (dense sensing's cell ids): materialise it to write rows
                    kept = kept.contiguous()
                kept[idx] = new[idx]
                merged[name] = kept
        self.perception = Perception(**merged)

    def step(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """Apply active forces ``action`` [E, N, 2]; returns (obs, reward, terminated, truncated, info)."""
        expected = (self.n_envs, self.config.n_robots, 2)
        if tuple(action.shape) != expected:
            raise ConfigError(f"action has shape {tuple(action.shape)}, expected {expected}")
        action = action.to(device=self.device, dtype=torch.float32)
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action)).any(-1).nonzero()[0].tolist()
            raise ConfigError(f"action contains NaN/inf (first at env {bad[0]}, robot {bad[1]})")
        action = action.clamp(-1.0, 1.0)
        k = self.config.switch_every
        if k is not None:  # sequential mode: the next shape becomes the target at the start of step k*K
            switch = ((self.elapsed > 0) & (self.elapsed % k == 0)).nonzero().flatten()
            if switch.numel():
                nxt = (self.shape_index[switch] + 1) % len(self.regions)
                self._place_target(nxt, self.rotation[switch], self.offset[switch], switch)
        pos, vel = integrate(self.pos, self.vel, action, self.config.physics, self.pairs)
        if self.immobile is not None:
            still = self.immobile.unsqueeze(-1)
            pos, vel = torch.where(still, self.pos, pos), vel.masked_fill(still, 0.0)
        self.pos, self.vel = pos, vel
        self.elapsed += 1
        self.perception = self.perceive()
        reward = (
            self.reward_fn(self)
            if self.reward_fn is not None
            else torch.zeros(self.n_envs, self.config.n_robots, device=self.device)
        )
        terminated = torch.zeros(self.n_envs, dtype=torch.bool, device=self.device)
        ms = self.config.max_steps
        truncated = self.elapsed >= ms if ms is not None else torch.zeros_like(terminated)
        return self.observation(), reward, terminated, truncated, self._info()

    def _info(self) -> dict:
        p = self.perception
        return {
            "in_region": p.in_region,
            "collisions": p.collisions,
            "n_collision_pairs": p.n_collision_pairs,
            "neighbor_ids": p.neighbor_ids,
            "target_cell": p.target_cell,
            "unoccupied_cell_ids": p.free_cell_ids,
            "occupied": p.occupied,
        }

    # ------------------------------------------------------------------ sensing
    def perceive(self) -> Perception:
        """Neighbours, target cell, occupancy and listed cells for the current state."""
        cfg = self.config
        pos, E, N = self.pos, self.n_envs, cfg.n_robots
        if self.pairs == "list":  # every robot within the widest pair rule, nearest first
            reach = max(cfg.r_sense, 2.0 * cfg.r_avoid)
            pair_ids, pair = within_radius(pos, reach, cfg.physics.arena_half)
            neighbor_ids, nmask, collisions, n_collision_pairs = neighbours_in_list(
                pair_ids, pair, cfg.n_hn, cfg.r_sense, 2.0 * cfg.r_avoid
            )
        else:
            reach = math.inf
            pair_ids, pair = None, pair_distances(pos)
            neighbor_ids, nmask, collisions, n_collision_pairs = neighbours_in_pair_matrix(
                pair, cfg.n_hn, cfg.r_sense, 2.0 * cfg.r_avoid
            )

        keys = random_keys(self.generator, E, self.cells.shape[1], self.device) if cfg.obs_layout == "paper" else None
        rule = SensingRule(r_avoid=cfg.r_avoid, r_sense=cfg.r_sense, layout=cfg.obs_layout, n_hc=cfg.n_hc)
        if self.lattice is None:
            cells = self._sense_dense(pos, self.cells, self.cell_valid, self.l_cell, rule, keys)
        else:
            cos, sin = torch.cos(self.rotation), torch.sin(self.rotation)
            cells = self._sense_grid(
                self.lattice, pos, self.grid_world, self.cells, self.cell_valid, self.l_cell,
                self.shape_index, cos, sin, self.offset, rule, keys,
            )  # fmt: skip
        target_cell = torch.gather(self.cells, 1, cells.target_id.unsqueeze(-1).expand(E, N, 2))
        if cells.obs_xy is not None:  # the compiled sensing wrote them
            obs_pos, free_pos = cells.obs_xy, cells.free_xy
        else:
            obs_pos = self._cell_positions(cells.obs_ids, cells.obs_mask)
            paper = cfg.obs_layout == "paper"
            free_pos = obs_pos if paper else self._cell_positions(cells.free_ids, cells.free_mask)
        return Perception(
            neighbor_ids=neighbor_ids,
            neighbor_mask=nmask,
            pair_dist=pair,
            pair_ids=pair_ids,
            pair_reach=torch.full((E,), reach, device=self.device),
            target_cell=target_cell,
            target_cell_id=cells.target_id,
            in_region=cells.in_region,
            occupied=cells.occupied,
            obs_cell_ids=cells.obs_ids,
            obs_cell_mask=cells.obs_mask,
            obs_cell_pos=obs_pos,
            free_cell_ids=cells.free_ids,
            free_cell_mask=cells.free_mask,
            free_cell_pos=free_pos,
            collisions=collisions,
            n_collision_pairs=n_collision_pairs,
            cell_window_ids=cells.window_ids,
            window_distances=cells.window_distances,
        )

    def _cell_positions(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``[E, N, M, 2]`` world positions of the cells ``ids`` ``[E, N, M]`` (0 where ``mask`` is False)."""
        E, C = self.cells.shape[:2]
        # each float32 (x, y) pair read as one 64-bit word: one gather per env's row of words, then the zero
        # word (0.0, 0.0) where padded; 3-4x faster than advanced indexing of [.., 2] rows
        words = self.cells.contiguous().view(torch.int64).view(E, C)
        picked = torch.gather(words, 1, ids.clamp_min(0).view(E, -1)).view(ids.shape).masked_fill_(~mask, 0)
        return picked.view(torch.float32).view(*ids.shape, 2)

    # ------------------------------------------------------------------ observation
    def observation(self) -> torch.Tensor:
        """``[E, N, obs_dim]`` observation vectors for the current perception (see the class docstring).

        Built once per state: ``step`` returns it and a controller asking again gets the same tensor. Any new
        perception, position or velocity tensor, or an in-place change to one of them or to the returned
        tensor, builds it again."""
        key = (self.perception, self.pos, self.pos._version, self.vel, self.vel._version)
        cached = self._observation_cache
        if cached is not None and _same_state(cached[0], key) and cached[1]._version == cached[2]:
            return cached[1]
        obs = self._build_observation()
        self._observation_cache = (key, obs, obs._version)
        return obs

    def _build_observation(self) -> torch.Tensor:
        """On the CPU the compiled loop of :mod:`lamarl.tasks.observation_kernel` (the same numbers)."""
        grad = torch.is_grad_enabled() and (self.pos.requires_grad or self.vel.requires_grad)
        compiled = (
            kernel("lamarl.tasks.observation_kernel", "observation_kernel") if self.device.type == "cpu" else None
        )
        if compiled is not None and not grad:  # the loop writes plain numbers: no gradient flows through it
            return compiled(self.pos, self.vel, self.perception, self.config.obs_layout == "official")
        return self._observation_torch()

    def _observation_torch(self) -> torch.Tensor:
        cfg, p = self.config, self.perception
        E, N = self.n_envs, cfg.n_robots
        safe = p.neighbor_ids.clamp_min(0)
        gather = lambda t: torch.gather(t.unsqueeze(1).expand(E, N, N, 2), 2, safe.unsqueeze(-1).expand(-1, -1, -1, 2))
        nmask = p.neighbor_mask.unsqueeze(-1)
        rel_p = (gather(self.pos) - self.pos.unsqueeze(2)) * nmask
        rel_v = (gather(self.vel) - self.vel.unsqueeze(2)) * nmask
        neighbours = torch.cat([rel_p, rel_v], -1).reshape(E, N, 4 * cfg.n_hn)
        inside = p.in_region.unsqueeze(-1)
        target_rel = torch.where(inside, torch.zeros_like(self.pos), p.target_cell - self.pos)
        cells_rel = (p.obs_cell_pos - self.pos.unsqueeze(2)).masked_fill_(~p.obs_cell_mask.unsqueeze(-1), 0.0)
        cells_rel = cells_rel.reshape(E, N, 2 * cfg.n_hc)
        parts = [self.pos, self.vel, neighbours, target_rel]
        if cfg.obs_layout == "official":
            parts.append(torch.where(inside, torch.zeros_like(self.vel), -self.vel))
        parts.append(cells_rel)
        return torch.cat(parts, -1)
