"""One evaluation for every method: a controller or policy x shapes -> M1 / M2 table.

A *controller* is any callable ``task -> action [n_envs, n_robots, 2]`` (Mean-shift, rule, random, a
prior policy from a function bundle, a learned actor). As in the paper, each shape is evaluated at a
fixed pose (no rotation, centred) for 300 steps, and metrics are reported as mean (std) over the steps
(and over ``n_envs`` independent initial states).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import torch

from lamarl.metrics import coverage_rate, voronoi_uniformity, voronoi_uniformity_normalized
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

Controller = Callable[[AssemblyTask], torch.Tensor]


@dataclass
class Rollout:
    """Per-step records of one batched run. T steps, E envs, N robots."""

    coverage: torch.Tensor  # [T, E] M1
    uniformity: torch.Tensor  # [T, E] M2 (paper: variance of Voronoi counts)
    uniformity_normalized: torch.Tensor  # [T, E] authors' normalised M2
    collisions: torch.Tensor  # [T, E] colliding pairs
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
    m2n_mean: float
    m2n_std: float
    collisions: int  # colliding pairs summed over steps and envs
    collision_steps: float  # fraction of (step, env) with at least one collision
    mean_reward: float
    steps: int
    n_envs: int
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def rollout(
    task: AssemblyTask, controller: Controller, steps: int, record: bool = False,
    progress: Callable[[int], None] | None = None,
) -> Rollout:
    """Run ``steps`` steps from the task's current state, recording metrics after every step."""
    cov, uni, unin, col, rew, shp = [], [], [], [], [], []
    pos_log = [task.pos.clone()] if record else None
    vel_log = [task.vel.clone()] if record else None
    r_avoid = task.config.r_avoid
    sim_seconds = 0.0
    with torch.no_grad():
        for _ in range(steps):
            action = controller(task)
            t0 = time.perf_counter()
            _, reward, _, _, info = task.step(action)
            sim_seconds += time.perf_counter() - t0
            cov.append(coverage_rate(task.pos, task.cells, task.cell_valid, r_avoid))
            uni.append(voronoi_uniformity(task.pos, task.cells, task.cell_valid))
            unin.append(voronoi_uniformity_normalized(task.pos, task.cells, task.cell_valid))
            col.append(info["n_collision_pairs"])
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
        uniformity_normalized=torch.stack(unin),
        collisions=torch.stack(col),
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

    m1, m2, m2n = ms(run.coverage), ms(run.uniformity), ms(run.uniformity_normalized)
    cols = run.collisions[sel]
    return ShapeResult(
        shape=name,
        m1_mean=m1[0],
        m1_std=m1[1],
        m2_mean=m2[0],
        m2_std=m2[1],
        m2n_mean=m2n[0],
        m2n_std=m2n[1],
        collisions=int(cols.sum()),
        collision_steps=float((cols > 0).double().mean()),
        mean_reward=float(run.reward[sel].double().mean()),
        steps=int(sel.any(1).sum()),
        n_envs=run.coverage.shape[1],
    )


def average_row(results: list[ShapeResult]) -> ShapeResult:
    """The paper's ``Avg`` row: the mean of each column over shapes."""
    n = len(results)
    mean = lambda attr: sum(getattr(r, attr) for r in results) / n
    return ShapeResult(
        shape="Avg",
        m1_mean=mean("m1_mean"),
        m1_std=mean("m1_std"),
        m2_mean=mean("m2_mean"),
        m2_std=mean("m2_std"),
        m2n_mean=mean("m2n_mean"),
        m2n_std=mean("m2n_std"),
        collisions=sum(r.collisions for r in results),
        collision_steps=mean("collision_steps"),
        mean_reward=mean("mean_reward"),
        steps=results[0].steps,
        n_envs=results[0].n_envs,
    )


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
    progress: Callable[[str], None] | None = None,
) -> tuple[list[ShapeResult], dict[str, Rollout]]:
    """The paper's table: each shape on its own, fixed pose, ``steps`` steps from a seeded reset."""
    results, runs = [], {}
    for shape in shapes:
        cfg = config.model_copy(update={"shapes": (shape,), "switch_every": None, "max_steps": None})
        task = AssemblyTask(cfg, n_envs=n_envs, device=device, reward_fn=reward_fn)
        task.reset(seed=seed)
        task.set_target(0, 0.0, (0.0, 0.0))
        task.perception = task.perceive()
        run = rollout(task, make_controller(task), steps)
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
    """The paper's Fig. 5: one swarm assembles ``shapes`` in turn, switching every ``steps_per_shape``."""
    cfg = config.model_copy(update={"shapes": tuple(shapes), "switch_every": steps_per_shape, "max_steps": None})
    task = AssemblyTask(cfg, n_envs=n_envs, device=device, reward_fn=reward_fn)
    task.reset(seed=seed)
    task.set_target(0, 0.0, (0.0, 0.0))
    task.perception = task.perceive()
    controller = make_controller(task)
    run = rollout(task, controller, steps_per_shape * len(shapes), record=record, progress=progress)
    # metrics of step t belong to the shape targeted during that step (before a switch at its end)
    t = torch.arange(run.coverage.shape[0], device=run.coverage.device)
    segment = (t // steps_per_shape).unsqueeze(1).expand_as(run.coverage)
    results = [summarize(task.regions[k].name, run, segment == k) for k in range(len(shapes))]
    return results, run, task
