"""``lamarl eval``: any policy or controller on shapes, in the per-shape or the sequential protocol (Table I)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from lamarl.cli.common import (
    ActuationDelayOpt,
    ControlPeriodOpt,
    DeadAfterOpt,
    DeadRobotsOpt,
    DeviceOpt,
    JsonOpt,
    MessageDropOpt,
    PositionNoiseOpt,
    SeedOpt,
    SensingDelayOpt,
    VelocityNoiseOpt,
    check_media,
    emit_json,
    fault_config,
    results_table,
    set_threads,
    shape_names,
    shapes_option,
    stderr,
    swarm_fields,
)
from lamarl.errors import ConfigError
from lamarl.methods import CONTROLLERS, choices


def evaluate(
    policy: str | None = typer.Argument(
        None,
        help="run directory, policy file, or a shipped policy: shipped, shipped-authors, shipped-mdr, shipped-airl, "
        "shipped-real-robots, shipped-generated",
    ),
    controller: str | None = typer.Option(
        None, "--controller", help=f"evaluate a controller instead: {choices(CONTROLLERS)}"
    ),
    functions: str | None = typer.Option(None, "--functions", help="bundle for --controller prior (and mean reward)"),
    shapes: list[str] = shapes_option("A..Z,plus"),
    protocol: str = typer.Option(
        "per-shape",
        "--protocol",
        help="per-shape (each shape from a seeded random start) | sequential (one swarm assembles the shapes in turn, Table I / Fig. 5)",
    ),
    steps: int = typer.Option(300, "--steps", min=1, help="steps per shape"),
    seed: int = SeedOpt,
    envs: int = typer.Option(1, "--envs", min=1, help="independent initial states per shape"),
    robots: int | None = typer.Option(
        None, "--robots", min=1, help="swarm size (default: the policy's, or 30); the sizes keep the density"
    ),
    setting: str | None = typer.Option(
        None, "--setting", help="simulation | real-robots (default: the policy's own; sizes keep the density)"
    ),
    area: float | None = typer.Option(
        None, "--area", min=0.001, help="shape area (m^2) to evaluate on (default: the policy's, or the density rule)"
    ),
    png: Path | None = typer.Option(None, "--png", help="trajectory panels of the table's rollouts (env 0)"),
    gif: Path | None = typer.Option(None, "--gif", help="animation (env 0): the first shape, or the whole sequence"),
    mp4: Path | None = typer.Option(None, "--mp4", help="the same animation as MP4 (needs lamarl[video])"),
    fps: float = typer.Option(15, "--fps", min=0.1, help="animation frames per second (a frame every 5 steps)"),
    size: int = typer.Option(480, "--size", min=64, help="animation width and height in pixels"),
    position_noise: float = PositionNoiseOpt,
    velocity_noise: float = VelocityNoiseOpt,
    sensing_delay: int = SensingDelayOpt,
    message_drop: float = MessageDropOpt,
    control_period: int = ControlPeriodOpt,
    actuation_delay: int = ActuationDelayOpt,
    dead_robots: int = DeadRobotsOpt,
    dead_after: int = DeadAfterOpt,
    device: str = DeviceOpt,
    json_out: bool = JsonOpt,
) -> None:
    """The paper's table for one method: M1 / M2 mean (std) and colliding pairs per step, shape by shape,
    optionally under the faults of real robots (noise, delays, lost messages, a slower loop, dead robots)."""
    from lamarl.evaluate import PROTOCOLS, average_row, evaluate_sequence, evaluate_shapes
    from lamarl.methods import resolve
    from lamarl.tasks.assembly import AssemblyConfig
    from lamarl.viz import write_media

    set_threads(device)
    if policy == "" or controller == "":
        raise ConfigError("an empty name: give a POLICY (run dir, file or 'shipped') or --controller NAME")
    if (policy is None) == (controller is None):
        raise ConfigError("give either a POLICY (run dir, file or 'shipped') or --controller, not both or neither")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    check_media(png, gif, mp4)
    faults = fault_config(
        position_noise=position_noise, velocity_noise=velocity_noise, sensing_delay=sensing_delay,
        message_drop=message_drop, control_period=control_period, actuation_delay=actuation_delay,
        dead_robots=dead_robots, dead_after=dead_after,
    )  # fmt: skip
    bundle = None
    if functions is not None:
        from lamarl.functions.bundle import load_bundle

        bundle = load_bundle(functions)
    make, task_cfg = resolve(policy or controller, bundle=bundle)
    name = f"policy {policy}" if policy else controller
    task_cfg = (task_cfg or AssemblyConfig()).model_copy(update={"max_steps": None})
    if robots is not None or setting is not None:
        task_cfg = task_cfg.with_swarm(**swarm_fields(setting, robots, None, None))
    if area is not None:
        task_cfg = task_cfg.model_copy(update={"area": area})
    names = shape_names(shapes)
    task_cfg.check_shapes(names)
    if dead_robots > task_cfg.n_robots:
        raise ConfigError(f"--dead-robots {dead_robots} but the swarm has {task_cfg.n_robots} robots")
    record = bool(png or gif or mp4)
    reward_fn = bundle.reward if bundle is not None else None
    with Progress(
        TextColumn("[bold]eval"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=stderr
    ) as bar:
        if protocol == "per-shape":
            job = bar.add_task("eval", total=len(names))
            results, by_shape = evaluate_shapes(
                make,
                names,
                task_cfg,
                steps=steps,
                seed=seed,
                n_envs=envs,
                device=device,
                reward_fn=reward_fn,
                record=record,
                progress=lambda _: bar.advance(job),
                faults=faults,
            )
            runs = [(by_shape[r.shape], [_region(n, task_cfg)]) for r, n in zip(results, names)]
        else:
            job = bar.add_task("eval", total=len(names) * steps)
            results, run, task = evaluate_sequence(
                make,
                names,
                task_cfg,
                steps_per_shape=steps,
                seed=seed,
                n_envs=envs,
                device=device,
                reward_fn=reward_fn,
                record=record,
                progress=lambda n: bar.advance(job, n),
                faults=faults,
            )
            runs = [(run, task.regions)]
    rows = results + ([average_row(results)] if len(results) > 1 else [])
    media = (
        write_media(
            runs,
            steps,
            task_cfg.r_avoid,
            png=png,
            gif=gif,
            mp4=mp4,
            title=name,
            fps=fps,
            size=size,
            arena_half=task_cfg.physics.arena_half,
            results=results,
            seed=seed,
        )
        if record
        else []
    )
    if json_out:
        emit_json(
            {
                "method": name,
                "protocol": protocol,
                "steps": steps,
                "seed": seed,
                "envs": envs,
                "robots": task_cfg.n_robots,
                "faults": faults.model_dump(),
                "results": [r.to_dict() for r in rows],
                "media": media,
            }
        )
        return
    under = "" if not faults.any else f", faults: {faults.describe()}"
    title = f"{name}: {protocol}, {steps} steps per shape, seed {seed}{under}"
    Console().print(results_table(title, rows, show_reward=bundle is not None))
    for m in media:
        Console().print(f"wrote {m}")


def _region(shape: str, cfg):
    from lamarl.shapes import get_shape

    return get_shape(shape, scaling=cfg.scaling, area=cfg.area, height=cfg.height, cell_size=cfg.cell_size)


def register(app: typer.Typer) -> None:
    app.command("eval")(evaluate)
