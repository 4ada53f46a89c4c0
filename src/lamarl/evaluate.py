"""One evaluation for every method: a controller or policy x shapes -> M1 / M2 table.

A *controller* (:class:`lamarl.controllers.base.Controller`) is any callable ``task -> action
[n_envs, n_robots, 2]`` reading the task's state view (Mean-shift, rule, random, a prior policy from a
function bundle, a learned actor); the metrics read the same view. Metrics are reported as mean (std)
over the steps (and over ``n_envs`` independent initial states). Two protocols:

* ``per-shape``: each shape on its own at a fixed pose (no rotation, centred), ``steps`` steps from a
  seeded random start;
* ``sequential`` (the paper's Table I and Fig. 5): one swarm starts at the initial position and assembles
  the shapes one after another, ``steps`` steps each.

Every colliding pair of every step is also located: ``entry`` when a robot of the pair is outside the
shape, ``edge`` when one sits on the shape's outermost ring of cells (its nearest cell has fewer than four
neighbours), ``interior`` otherwise.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import torch

from lamarl.controllers.base import Controller
from lamarl.faults import FaultConfig, Faults
from lamarl.metrics import coverage_rate, official_uniformity_of_counts, uniformity_of_counts, voronoi_counts
from lamarl.sim.neighbours import pair_values
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask
from lamarl.tasks.base import StateView


@dataclass
class Rollout:
    """Per-step records of one batched run. T steps, E envs, N robots."""

    coverage: torch.Tensor  # [T, E] M1
    uniformity: torch.Tensor  # [T, E] M2 (paper: variance of Voronoi counts)
    uniformity_official: torch.Tensor  # [T, E] the authors' M2 formula
    collisions: torch.Tensor  # [T, E] colliding pairs
    collision_places: torch.Tensor  # [T, E, 3] colliding pairs at entry, edge, interior
    reward: torch.Tensor  # [T, E] mean reward over robots
    shape_index: torch.Tensor  # [T, E]
    positions: torch.Tensor | None  # [T + 1, E, N, 2] when recorded
    velocities: torch.Tensor | None  # [T + 1, E, N, 2] when recorded
    sim_seconds: float


@dataclass
class ShapeResult:
    shape: str
    m1_mean: float
    m1_std: float
    m2_mean: float
    m2_std: float
    m2_official_mean: float  # the authors' formula, see lamarl.metrics
    m2_official_std: float
    collisions: float  # colliding pairs summed over steps and envs (the Avg row: averaged over shapes)
    collision_steps: float  # fraction of (step, env) with at least one collision
    collisions_per_step: float  # colliding pairs per step (mean over envs)
    collisions_per_step_last_100: float  # the same over the last 100 steps of the shape
    m1_last_100: float  # M1 over the last 100 steps of the shape (the assembled swarm)
    m2_last_100: float  # M2 over the last 100 steps of the shape
    collisions_entry: float  # colliding pairs summed over steps, by place (see the module docstring)
    collisions_edge: float
    collisions_interior: float
    mean_reward: float
    steps: int
    n_envs: int
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        doc = asdict(self)
        # JSON compatibility: ``m2n_*`` held a min-max variance of our own before 0.2; it now carries the
        # authors' formula, under its own name too
        doc["m2n_mean"], doc["m2n_std"] = self.m2_official_mean, self.m2_official_std
        return doc


def boundary_cells(cells: torch.Tensor, cell_valid: torch.Tensor, l_cell: torch.Tensor) -> torch.Tensor:
    """``[E, C]`` bool: valid cells with fewer than 4 valid grid neighbours (the shape's rim). Neighbours are
    the cells within 1.01 cell sides, found by a k-d tree: C log C, not C^2, for a 1000-robot shape."""
    from scipy.spatial import cKDTree

    rim = torch.zeros_like(cell_valid)
    for e in range(cells.shape[0]):
        idx = cell_valid[e].nonzero().flatten()
        xy = cells[e, idx].double().cpu().numpy()
        pairs = cKDTree(xy).query_pairs(1.01 * float(l_cell[e]), output_type="ndarray")
        degree = np.bincount(pairs.ravel(), minlength=len(xy))
        rim[e, idx] = torch.as_tensor(degree < 4, device=cells.device)
    return rim


def collision_places(state: StateView, rim: torch.Tensor) -> torch.Tensor:
    """``[E, 3]`` colliding pairs of the state at entry, edge and interior (``rim``: :func:`boundary_cells`)."""
    p = state.perception
    N = state.n_robots
    close = p.pair_dist < 2.0 * state.r_avoid  # [E, N, P]
    partner = torch.arange(N, device=close.device).view(1, 1, N) if p.pair_ids is None else p.pair_ids
    close &= partner > torch.arange(N, device=close.device).view(1, N, 1)  # each pair once
    outside = ~p.in_region
    near_rim = torch.gather(rim, 1, p.target_cell_id)  # the robot's nearest cell is on the outermost ring
    pair = lambda flag: flag.unsqueeze(2) | pair_values(flag.unsqueeze(-1), p.pair_ids).squeeze(-1)
    entry = close & pair(outside)
    edge = close & ~entry & pair(near_rim)
    interior = close & ~entry & ~edge
    return torch.stack([entry.sum((1, 2)), edge.sum((1, 2)), interior.sum((1, 2))], -1)


def rollout(
    task: AssemblyTask,
    controller: Controller,
    steps: int,
    record: bool = False,
    progress: Callable[[int], None] | None = None,
) -> Rollout:
    """Run ``steps`` steps from the task's current state, recording metrics after every step."""
    cov, uni, unio, col, place, rew, shp = [], [], [], [], [], [], []
    start = task.state
    pos_log = [start.position.clone()] if record else None
    vel_log = [start.velocity.clone()] if record else None
    sim_seconds = 0.0
    rim, rim_shapes = None, None
    with torch.no_grad():
        for _ in range(steps):
            action = controller(task)
            t0 = time.perf_counter()
            _, reward, _, _, info = task.step(action)
            sim_seconds += time.perf_counter() - t0
            s = task.state
            if rim is None or not torch.equal(rim_shapes, s.shape_index):  # the target changed
                rim, rim_shapes = boundary_cells(s.cells, s.cell_valid, s.l_cell), s.shape_index.clone()
            cov.append(coverage_rate(s.position, s.cells, s.cell_valid, s.r_avoid))
            counts = voronoi_counts(s.position, s.cells, s.cell_valid)
            uni.append(uniformity_of_counts(counts))
            unio.append(official_uniformity_of_counts(counts))
            col.append(info["n_collision_pairs"])
            place.append(collision_places(s, rim))
            rew.append(reward.float().mean(-1))
            shp.append(s.shape_index.clone())
            if record:
                pos_log.append(s.position.clone())
                vel_log.append(s.velocity.clone())
            if progress:
                progress(1)
    return Rollout(
        coverage=torch.stack(cov),
        uniformity=torch.stack(uni),
        uniformity_official=torch.stack(unio),
        collisions=torch.stack(col),
        collision_places=torch.stack(place),
        reward=torch.stack(rew),
        shape_index=torch.stack(shp),
        positions=torch.stack(pos_log) if record else None,
        velocities=torch.stack(vel_log) if record else None,
        sim_seconds=sim_seconds,
    )


def summarize(name: str, run: Rollout, select: torch.Tensor | None = None) -> ShapeResult:
    """Mean (std) over steps and envs, restricted to the (step, env) entries in ``select``."""
    sel = torch.ones_like(run.coverage, dtype=torch.bool) if select is None else select

    def ms(x: torch.Tensor) -> tuple[float, float]:
        v = x[sel].double()
        return float(v.mean()), float(v.std(unbiased=False)) if v.numel() > 1 else 0.0

    m1, m2, m2o = ms(run.coverage), ms(run.uniformity), ms(run.uniformity_official)
    cols = run.collisions[sel]
    steps = sel.any(1).nonzero().flatten()
    last = steps[-100:]
    places = run.collision_places[sel].sum(0)
    n_envs = run.coverage.shape[1]
    return ShapeResult(
        shape=name,
        m1_mean=m1[0],
        m1_std=m1[1],
        m2_mean=m2[0],
        m2_std=m2[1],
        m2_official_mean=m2o[0],
        m2_official_std=m2o[1],
        collisions=int(cols.sum()),
        collision_steps=float((cols > 0).double().mean()),
        collisions_per_step=float(cols.double().sum()) / max(steps.numel() * n_envs, 1),
        collisions_per_step_last_100=float(run.collisions[last].double().mean()) if last.numel() else 0.0,
        m1_last_100=float(run.coverage[last].double().mean()) if last.numel() else 0.0,
        m2_last_100=float(run.uniformity[last].double().mean()) if last.numel() else 0.0,
        collisions_entry=int(places[0]),
        collisions_edge=int(places[1]),
        collisions_interior=int(places[2]),
        mean_reward=float(run.reward[sel].double().mean()),
        steps=int(steps.numel()),
        n_envs=n_envs,
    )


_AVERAGED = (
    "m1_mean",
    "m1_std",
    "m2_mean",
    "m2_std",
    "m2_official_mean",
    "m2_official_std",
    "collisions",
    "collision_steps",
    "collisions_per_step",
    "collisions_per_step_last_100",
    "m1_last_100",
    "m2_last_100",
    "collisions_entry",
    "collisions_edge",
    "collisions_interior",
    "mean_reward",
)


def average_row(results: list[ShapeResult]) -> ShapeResult:
    """The paper's ``Avg`` row: the mean of every column over shapes."""
    n = len(results)
    means = {attr: sum(getattr(r, attr) for r in results) / n for attr in _AVERAGED}
    return ShapeResult(shape="Avg", steps=results[0].steps, n_envs=results[0].n_envs, **means)


@dataclass(frozen=True)
class Column:
    """One column of the results tables: its markdown header, its terminal header (80 columns), its text."""

    header: str
    short: str
    cell: Callable[[ShapeResult], str]
    last_100: bool = False  # a column of the last 100 steps: left out where a shape runs at most 100 steps


def _rate(x: float) -> str:
    from lamarl.tables import rate

    return rate(x)


#: The columns of every results table (terminal, markdown, comparison), in order.
TABLE_COLUMNS: tuple[Column, ...] = (
    Column("M1 coverage", "M1", lambda r: f"{r.m1_mean:.3f} ({r.m1_std:.3f})"),
    Column("M2 uniformity", "M2", lambda r: f"{r.m2_mean:.1f} ({r.m2_std:.1f})"),
    Column("M2 authors' formula", "M2 auth", lambda r: f"{r.m2_official_mean:.2f} ({r.m2_official_std:.2f})"),
    Column("colliding pairs / step", "pairs", lambda r: _rate(r.collisions_per_step)),
    Column("pairs / step, last 100", "pairs\nlast100", lambda r: _rate(r.collisions_per_step_last_100), True),
    Column("M1, last 100", "M1\nlast100", lambda r: f"{r.m1_last_100:.3f}", True),
    Column("M2, last 100", "M2\nlast100", lambda r: f"{r.m2_last_100:.1f}", True),
)
#: header -> cell text, every column (the comparison's markdown reads this).
COLUMNS: dict[str, Callable[[ShapeResult], str]] = {c.header: c.cell for c in TABLE_COLUMNS}

Protocol = Literal["per-shape", "sequential"]
PROTOCOLS: tuple[str, ...] = ("per-shape", "sequential")


@dataclass(frozen=True)
class _Setup:
    """What both protocols share: the task settings, the seeded start and the controller factory."""

    make_controller: Callable[[AssemblyTask], Controller]
    config: AssemblyConfig
    seed: int
    n_envs: int
    device: str
    reward_fn: Callable[[AssemblyTask], torch.Tensor] | None
    record: bool
    faults: FaultConfig | None = None

    def run(
        self,
        shapes: tuple[str, ...],
        switch_every: int | None,
        steps: int,
        progress: Callable[[int], None] | None = None,
    ) -> tuple[AssemblyTask, Rollout]:
        """A task on ``shapes`` from the seeded random start, its first shape at the fixed evaluation pose
        (no rotation, centred), rolled out for ``steps`` steps, at the task's area (never a training curriculum's)."""
        update = {"shapes": shapes, "switch_every": switch_every, "max_steps": None, "areas": None}
        cfg = self.config.model_copy(update=update)
        task = AssemblyTask(cfg, n_envs=self.n_envs, device=self.device, reward_fn=self.reward_fn)
        task.reset(seed=self.seed)
        task.set_target(0, 0.0, (0.0, 0.0))
        controller = self.make_controller(task)
        if self.faults is not None and self.faults.any:
            controller = Faults(self.faults, seed=self.seed)(controller)
        return task, rollout(task, controller, steps, record=self.record, progress=progress)


def evaluate_shapes(
    make_controller: Callable[[AssemblyTask], Controller],
    shapes: Iterable[str],
    config: AssemblyConfig,
    *,
    steps: int = 300,
    seed: int = 0,
    n_envs: int = 1,
    device: str = "cpu",
    reward_fn: Callable[[AssemblyTask], torch.Tensor] | None = None,
    record: bool = False,
    progress: Callable[[str], None] | None = None,
    faults: FaultConfig | None = None,
) -> tuple[list[ShapeResult], dict[str, Rollout]]:
    """The ``per-shape`` protocol: each shape on its own, fixed pose, ``steps`` steps from a seeded reset;
    under ``faults`` (:mod:`lamarl.faults`, seeded by ``seed``) when given."""
    setup = _Setup(make_controller, config, seed, n_envs, device, reward_fn, record, faults)
    results, runs = [], {}
    for shape in shapes:
        task, run = setup.run((shape,), None, steps)
        results.append(summarize(task.regions[0].name, run))
        runs[task.regions[0].name] = run
        if progress:
            progress(shape)
    return results, runs


def evaluate_sequence(
    make_controller: Callable[[AssemblyTask], Controller],
    shapes: list[str],
    config: AssemblyConfig,
    *,
    steps_per_shape: int = 300,
    seed: int = 0,
    n_envs: int = 1,
    device: str = "cpu",
    reward_fn: Callable[[AssemblyTask], torch.Tensor] | None = None,
    record: bool = False,
    progress: Callable[[int], None] | None = None,
    faults: FaultConfig | None = None,
) -> tuple[list[ShapeResult], Rollout, AssemblyTask]:
    """The ``sequential`` protocol (Fig. 5): one swarm assembles ``shapes`` in turn, ``steps_per_shape`` each;
    under ``faults`` when given."""
    setup = _Setup(make_controller, config, seed, n_envs, device, reward_fn, record, faults)
    task, run = setup.run(tuple(shapes), steps_per_shape, steps_per_shape * len(shapes), progress)
    # metrics of step t belong to the shape targeted during that step (before a switch at its end)
    t = torch.arange(run.coverage.shape[0], device=run.coverage.device)
    segment = (t // steps_per_shape).unsqueeze(1).expand_as(run.coverage)
    results = [summarize(task.regions[k].name, run, segment == k) for k in range(len(shapes))]
    return results, run, task
