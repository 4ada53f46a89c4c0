"""``lamarl simulate``: any controller, on shapes in sequence as in Fig. 5."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from lamarl.cli.common import (
    DeviceOpt,
    JsonOpt,
    ScalingOpt,
    SeedOpt,
    SettingOpt,
    SwarmRAvoidOpt,
    SwarmRobotsOpt,
    SwarmRSenseOpt,
    check_media,
    emit_json,
    results_table,
    set_threads,
    shape_names,
    shapes_option,
    stderr,
    task_config,
)
from lamarl.methods import CONTROLLERS, choices


def run_sequence(
    controller_name: str,
    shapes: list[str],
    config,
    *,
    steps: int,
    seed: int,
    envs: int,
    device: str,
    functions: str | None = None,
    record: bool = False,
):
    """Evaluate a controller on shapes in turn; returns (results, rollout, task, seconds)."""
    from lamarl.evaluate import evaluate_sequence
    from lamarl.methods import controller_method, make_controller

    bundle = None
    if functions is not None:
        from lamarl.functions.bundle import load_bundle

        bundle = load_bundle(functions)
    controller_method(controller_name)  # an unknown name fails before a bundle is asked for
    controller = make_controller(controller_name, bundle)
    config.check_shapes(shapes)
    with Progress(
        TextColumn("[bold]simulate"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("steps"),
        TimeRemainingColumn(),
        console=stderr,
        transient=True,
    ) as bar:
        job = bar.add_task("simulate", total=steps * len(shapes))
        results, run, task = evaluate_sequence(
            lambda task: controller,
            shapes,
            config,
            steps_per_shape=steps,
            seed=seed,
            n_envs=envs,
            device=device,
            reward_fn=bundle.reward if bundle is not None else None,
            record=record,
            progress=lambda n: bar.advance(job, n),
        )
    return results, run, task


def simulate(
    controller: str = typer.Option("meanshift", "--controller", help=choices(CONTROLLERS)),
    shape: list[str] = shapes_option("R", "target shapes, assembled in turn (Fig. 5)"),
    robots: int | None = SwarmRobotsOpt,
    r_avoid: float | None = SwarmRAvoidOpt,
    r_sense: float | None = SwarmRSenseOpt,
    setting: str = SettingOpt,
    area: float | None = typer.Option(
        None,
        "--area",
        min=0.001,
        help="shape area (m^2); default: the default density (1.6 m^2 for 30 robots at 0.1 m)",
    ),
    scaling: str = ScalingOpt,
    steps: int = typer.Option(300, "--steps", min=1, help="steps per shape"),
    seed: int = SeedOpt,
    envs: int = typer.Option(1, "--envs", min=1, help="parallel environments (independent initial states)"),
    functions: str | None = typer.Option(None, "--functions", help="function bundle (name or dir): prior and reward"),
    gif: Path | None = typer.Option(None, "--gif", help="write an animation of env 0 (GIF)"),
    mp4: Path | None = typer.Option(None, "--mp4", help="write an animation of env 0 (MP4, needs imageio-ffmpeg)"),
    png: Path | None = typer.Option(None, "--png", help="write trajectory panels of env 0 (PNG)"),
    fps: float = typer.Option(15, "--fps", min=0.1, help="animation frames per second (a frame every 5 steps)"),
    size: int = typer.Option(480, "--size", min=64, help="animation width and height in pixels"),
    obs_layout: str = typer.Option("paper", "--obs-layout", help="paper (190) or official (192)"),
    device: str = DeviceOpt,
    json_out: bool = JsonOpt,
) -> None:
    """Run a controller on one or more shapes in sequence and print M1 / M2 per shape."""
    from lamarl.viz import write_media

    set_threads(device)
    check_media(png, gif, mp4)
    shapes = shape_names(shape)
    config = task_config(robots, r_avoid, r_sense, scaling, setting, obs_layout=obs_layout, area=area)
    results, run, task = run_sequence(
        controller,
        shapes,
        config,
        steps=steps,
        seed=seed,
        envs=envs,
        device=device,
        functions=functions,
        record=bool(gif or mp4 or png),
    )
    media = (
        write_media(
            [(run, task.regions)],
            steps,
            config.r_avoid,
            png=png,
            gif=gif,
            mp4=mp4,
            title=controller,
            fps=fps,
            size=size,
            arena_half=config.physics.arena_half,
            results=results,
            seed=seed,
        )
        if (gif or mp4 or png)
        else []
    )
    total_steps = steps * len(shapes)
    speed = config.n_robots * envs * total_steps / max(run.sim_seconds, 1e-9)
    if json_out:
        emit_json(
            {
                "controller": controller,
                "functions": functions,
                "robots": config.n_robots,
                "envs": envs,
                "steps_per_shape": steps,
                "seed": seed,
                "results": [r.to_dict() for r in results],
                "robot_steps_per_s": speed,
                "sim_seconds": run.sim_seconds,
                "media": media,
            }
        )
        return
    console = Console()
    console.print(
        results_table(
            f"{controller} ({config.n_robots} robots, {steps} steps per shape, seed {seed})",
            results,
            show_reward=functions is not None,
        )
    )
    console.print(f"speed: {speed:,.0f} robot-steps/s (simulation only)")
    for m in media:
        console.print(f"wrote {m}")


def register(app: typer.Typer) -> None:
    app.command("simulate")(simulate)
