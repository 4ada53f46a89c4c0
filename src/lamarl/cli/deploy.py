"""``lamarl deploy rehearse``: an exported policy run the way robots run it (:mod:`lamarl.rehearsal`)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import get_args

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from lamarl.cli.common import (
    ActuationDelayOpt,
    ControlPeriodOpt,
    DeadAfterOpt,
    DeadRobotsOpt,
    JsonOpt,
    MessageDropOpt,
    PositionNoiseOpt,
    SeedOpt,
    SensingDelayOpt,
    VelocityNoiseOpt,
    emit_json,
    fault_config,
    results_table,
    set_threads,
    shape_names,
    shapes_option,
    stderr,
)
from lamarl.errors import ConfigError
from lamarl.tasks.assembly import InitMode

deploy_app = typer.Typer(
    help="Deployment: rehearse an exported policy in the simulator the way robots run it.", no_args_is_help=True
)


@deploy_app.command("rehearse")
def rehearse(
    policy: str = typer.Argument(
        ...,
        help="an exported policy (.onnx, from lamarl export), or a run directory / policy file / shipped name to export first",
    ),
    shapes: list[str] = shapes_option("R,T,B", "target shapes (the paper's real-robot shapes by default)"),
    protocol: str = typer.Option("sequential", "--protocol", help="per-shape | sequential (as lamarl eval)"),
    steps: int = typer.Option(300, "--steps", min=1, help="steps per shape"),
    seed: int = SeedOpt,
    envs: int = typer.Option(1, "--envs", min=1, help="independent swarms per shape"),
    robots: int | None = typer.Option(
        None, "--robots", min=1, help="swarm size (default: the policy's); sizes keep the density"
    ),
    setting: str | None = typer.Option(
        None,
        "--setting",
        help="simulation | real-robots: must be the policy's own (its robots build observations with its radii)",
    ),
    start: str | None = typer.Option(
        None,
        "--start",
        help="mixed | arena | cluster | line (the paper's real robots start in a line; default: the policy's)",
    ),
    compare: bool = typer.Option(
        False, "--compare", help="also run the batched evaluation of the same file and seed, and say where the two part"
    ),
    tolerance: float = typer.Option(
        1e-3, "--tolerance", min=0, help="positions this close (m) count as the same in --compare"
    ),
    position_noise: float = PositionNoiseOpt,
    velocity_noise: float = VelocityNoiseOpt,
    sensing_delay: int = SensingDelayOpt,
    message_drop: float = MessageDropOpt,
    control_period: int = ControlPeriodOpt,
    actuation_delay: int = ActuationDelayOpt,
    dead_robots: int = DeadRobotsOpt,
    dead_after: int = DeadAfterOpt,
    json_out: bool = JsonOpt,
) -> None:
    """Each robot one RobotRuntime (numpy + onnxruntime) fed only its own raw sensing by the simulator; the
    table of lamarl eval, optionally under faults, and with --compare the batched run beside it."""
    from lamarl.evaluate import PROTOCOLS, average_row, evaluate_sequence, evaluate_shapes
    from lamarl.rehearsal import OnnxController, RehearsalController, agreement
    from lamarl.tasks.assembly import SETTINGS

    set_threads("cpu")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    faults = fault_config(
        position_noise=position_noise, velocity_noise=velocity_noise, sensing_delay=sensing_delay,
        message_drop=message_drop, control_period=control_period, actuation_delay=actuation_delay,
        dead_robots=dead_robots, dead_after=dead_after,
    )  # fmt: skip
    if setting is not None and setting not in SETTINGS:
        raise ConfigError(f"--setting must be one of {', '.join(SETTINGS)}, got {setting!r}")
    names = shape_names(shapes)
    cfg = _swarm(policy)
    if setting is not None:
        wanted = {"r_avoid": 0.1, "r_sense": 0.4, **SETTINGS[setting]}
        if (cfg.r_avoid, cfg.r_sense) != (wanted["r_avoid"], wanted["r_sense"]):
            raise ConfigError(
                f"the policy was exported for r_avoid {cfg.r_avoid} m and r_sense {cfg.r_sense} m, not the "
                f"{setting} setting's {wanted['r_avoid']} and {wanted['r_sense']}: its robots build their "
                "observations with its own radii"
            )
    if robots is not None:
        cfg = cfg.with_swarm(n_robots=robots)
    cfg = cfg.model_copy(update={"max_steps": None})
    if start is not None:
        if start not in get_args(InitMode):
            raise ConfigError(f"--start must be one of {', '.join(get_args(InitMode))}, got {start!r}")
        cfg = cfg.model_copy(update={"init_mode": start})
    cfg.check_shapes(names)
    if dead_robots > cfg.n_robots:
        raise ConfigError(f"--dead-robots {dead_robots} but the swarm has {cfg.n_robots} robots")
    with tempfile.TemporaryDirectory() as scratch:
        onnx_path = _onnx_file(policy, Path(scratch))
        runs = {}
        makers = {"rehearsal": lambda task: RehearsalController(onnx_path, envs, cfg.n_robots, seed=seed)}
        if compare:
            makers["batched"] = lambda task: OnnxController(onnx_path)
        with Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
            console=stderr,
        ) as bar:  # fmt: skip
            for label, make in makers.items():
                common = dict(seed=seed, n_envs=envs, record=compare, faults=faults)
                if protocol == "per-shape":
                    job = bar.add_task(label, total=len(names))
                    results, by_shape = evaluate_shapes(
                        make, names, cfg, steps=steps, progress=lambda _, j=job: bar.advance(j), **common
                    )
                    rollouts = list(by_shape.values())
                else:
                    job = bar.add_task(label, total=len(names) * steps)
                    results, run, _ = evaluate_sequence(
                        make, names, cfg, steps_per_shape=steps, progress=lambda n, j=job: bar.advance(j, n), **common
                    )
                    rollouts = [run]
                runs[label] = (results + ([average_row(results)] if len(results) > 1 else []), rollouts)
    doc = {
        "policy": policy,
        "protocol": protocol,
        "steps": steps,
        "seed": seed,
        "envs": envs,
        "robots": cfg.n_robots,
        "faults": faults.model_dump(),
        "results": [r.to_dict() for r in runs["rehearsal"][0]],
        "batched": None,
    }
    if compare:
        parts = [agreement(a, b, tolerance) for a, b in zip(runs["rehearsal"][1], runs["batched"][1])]
        doc["batched"] = {
            "results": [r.to_dict() for r in runs["batched"][0]],
            "agreement": [
                dict(p.to_dict(), shape=n) for p, n in zip(parts, names if protocol == "per-shape" else ["sequence"])
            ],
        }
    if json_out:
        emit_json(doc)
        return
    under = "" if not faults.any else f", faults: {faults.describe()}"
    console = Console()
    for label, (rows, _) in runs.items():
        console.print(results_table(f"{label}: {protocol}, {steps} steps per shape, seed {seed}{under}", rows))
    if compare:
        for a in doc["batched"]["agreement"]:
            console.print(
                f"{a['shape']}: the same within {a['tolerance']:g} m for {a['steps_equal']} of {a['steps']} steps "
                f"(M1 apart by at most {a['max_m1_difference_while_equal']:.1e} meanwhile); "
                f"{a['max_position_gap_final']:.3f} m apart at the end"
            )


def _is_onnx(policy: str) -> bool:
    return Path(policy).suffix.lower() == ".onnx"


def _swarm(policy: str):
    """The task the policy's robots were trained for: from the ONNX metadata, or from the policy file."""
    from lamarl.rehearsal import task_config_of

    if _is_onnx(policy):
        if not Path(policy).is_file():
            raise ConfigError(f"no ONNX file {policy!r}")
        return task_config_of(policy)
    from lamarl.learn.policy_file import load_policy

    return task_config_of(None, trained=load_policy(policy).task_config)


def _onnx_file(policy: str, scratch: Path) -> Path:
    """The ``.onnx`` file itself, or the policy exported into ``scratch``."""
    if _is_onnx(policy):
        return Path(policy)
    from lamarl.learn.onnx_export import export_onnx

    stderr.print(f"exporting {policy} to ONNX first", markup=False)
    return Path(export_onnx(policy, scratch / "policy.onnx")["path"])


def register(app: typer.Typer) -> None:
    app.add_typer(deploy_app, name="deploy")
