"""One evaluation for every method: a controller or policy x shapes -> M1 / M2 table.

A *controller* is any callable ``task -> action [n_envs, n_robots, 2]`` (Mean-shift, rule, random, a
prior policy from a function bundle, a learned actor). Metrics are reported as mean (std) over the steps
(and over ``n_envs`` independent initial states). Two protocols:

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
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable, Literal

import torch

from lamarl.metrics import coverage_rate, official_uniformity_of_counts, uniformity_of_counts, voronoi_counts
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

Controller = Callable[[AssemblyTask], torch.Tensor]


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
    """``[E, C]`` bool: valid cells with fewer than 4 valid grid neighbours (the shape's rim)."""
    d = torch.cdist(cells, cells)
    adjacent = (d < 1.01 * l_cell.view(-1, 1, 1)) & cell_valid.unsqueeze(1) & cell_valid.unsqueeze(2)
    return cell_valid & (adjacent.sum(-1) - 1 < 4)


def collision_places(task: AssemblyTask, rim: torch.Tensor) -> torch.Tensor:
    """``[E, 3]`` colliding pairs of the current state at entry, edge and interior."""
    p = task.perception
    close = torch.triu(p.pair_dist < 2.0 * task.config.r_avoid, diagonal=1)  # [E, N, N]
    outside = ~p.in_region
    nearest = torch.cdist(task.pos, task.cells).masked_fill(~task.cell_valid.unsqueeze(1), float("inf")).argmin(-1)
    near_rim = torch.gather(rim, 1, nearest)  # the robot sits on the outermost ring of cells
    pair = lambda flag: flag.unsqueeze(2) | flag.unsqueeze(1)
    entry = close & pair(outside)
    edge = close & ~entry & pair(near_rim)
    interior = close & ~entry & ~edge
    return torch.stack([entry.sum((1, 2)), edge.sum((1, 2)), interior.sum((1, 2))], -1)


def rollout(
    task: AssemblyTask, controller: Controller, steps: int, record: bool = False,
    progress: Callable[[int], None] | None = None,
) -> Rollout:
    """Run ``steps`` steps from the task's current state, recording metrics after every step."""
    cov, uni, unio, col, place, rew, shp = [], [], [], [], [], [], []
    pos_log = [task.pos.clone()] if record else None
    vel_log = [task.vel.clone()] if record else None
    r_avoid = task.config.r_avoid
    sim_seconds = 0.0
    rim, rim_shapes = None, None
    with torch.no_grad():
        for _ in range(steps):
            action = controller(task)
            t0 = time.perf_counter()
            _, reward, _, _, info = task.step(action)
            sim_seconds += time.perf_counter() - t0
            if rim is None or not torch.equal(rim_shapes, task.shape_index):  # the target changed
                rim, rim_shapes = boundary_cells(task.cells, task.cell_valid, task.l_cell), task.shape_index.clone()
            cov.append(coverage_rate(task.pos, task.cells, task.cell_valid, r_avoid))
            counts = voronoi_counts(task.pos, task.cells, task.cell_valid)
            uni.append(uniformity_of_counts(counts))
            unio.append(official_uniformity_of_counts(counts))
            col.append(info["n_collision_pairs"])
            place.append(collision_places(task, rim))
            rew.append(reward.float().mean(-1))
            shp.append(task.shape_index.clone())
            if record:
                pos_log.append(task.pos.clone())
                vel_log.append(task.vel.clone())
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


_AVERAGED = ("m1_mean", "m1_std", "m2_mean", "m2_std", "m2_official_mean", "m2_official_std", "collisions",
             "collision_steps", "collisions_per_step", "collisions_per_step_last_100", "m1_last_100",
             "m2_last_100", "collisions_entry",
             "collisions_edge", "collisions_interior", "mean_reward")


def average_row(results: list[ShapeResult]) -> ShapeResult:
    """The paper's ``Avg`` row: the mean of every column over shapes."""
    n = len(results)
    means = {attr: sum(getattr(r, attr) for r in results) / n for attr in _AVERAGED}
    return ShapeResult(shape="Avg", steps=results[0].steps, n_envs=results[0].n_envs, **means)


#: The columns of every results table (terminal, markdown, comparison): header -> cell text.
COLUMNS: dict[str, Callable[[ShapeResult], str]] = {
    "M1 coverage": lambda r: f"{r.m1_mean:.3f} ({r.m1_std:.3f})",
    "M2 uniformity": lambda r: f"{r.m2_mean:.1f} ({r.m2_std:.1f})",
    "M2 authors' formula": lambda r: f"{r.m2_official_mean:.2f} ({r.m2_official_std:.2f})",
    "colliding pairs / step": lambda r: f"{r.collisions_per_step:.2f}",
    "pairs / step, last 100": lambda r: f"{r.collisions_per_step_last_100:.2f}",
    "M1, last 100": lambda r: f"{r.m1_last_100:.3f}",
    "M2, last 100": lambda r: f"{r.m2_last_100:.1f}",
}

Protocol = Literal["per-shape", "sequential"]
PROTOCOLS: tuple[str, ...] = ("per-shape", "sequential")


def _start(config: AssemblyConfig, shapes: tuple[str, ...], switch_every: int | None, n_envs: int, device: str,
           reward_fn, seed: int) -> AssemblyTask:
    """A task on ``shapes`` from a seeded random start, its first shape at the fixed evaluation pose."""
    cfg = config.model_copy(update={"shapes": shapes, "switch_every": switch_every, "max_steps": None})
    task = AssemblyTask(cfg, n_envs=n_envs, device=device, reward_fn=reward_fn)
    task.reset(seed=seed)
    task.set_target(0, 0.0, (0.0, 0.0))
    task.perception = task.perceive()
    return task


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
) -> tuple[list[ShapeResult], dict[str, Rollout]]:
    """The ``per-shape`` protocol: each shape on its own, fixed pose, ``steps`` steps from a seeded reset."""
    results, runs = [], {}
    for shape in shapes:
        task = _start(config, (shape,), None, n_envs, device, reward_fn, seed)
        run = rollout(task, make_controller(task), steps, record=record)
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
) -> tuple[list[ShapeResult], Rollout, AssemblyTask]:
    """The ``sequential`` protocol (Fig. 5): one swarm assembles ``shapes`` in turn, ``steps_per_shape`` each."""
    task = _start(config, tuple(shapes), steps_per_shape, n_envs, device, reward_fn, seed)
    controller = make_controller(task)
    run = rollout(task, controller, steps_per_shape * len(shapes), record=record, progress=progress)
    # metrics of step t belong to the shape targeted during that step (before a switch at its end)
    t = torch.arange(run.coverage.shape[0], device=run.coverage.device)
    segment = (t // steps_per_shape).unsqueeze(1).expand_as(run.coverage)
    results = [summarize(task.regions[k].name, run, segment == k) for k in range(len(shapes))]
    return results, run, task
