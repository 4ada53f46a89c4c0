"""Options and helpers shared by the commands (task options, run directories, JSON output, tables)."""

from __future__ import annotations

import json
import sys

import torch
import typer
from rich.console import Console
from rich.table import Table

from lamarl.device import resolve_device
from lamarl.errors import ConfigError, validation_message
from lamarl.tables import result_rows
from lamarl.tasks.assembly import AssemblyConfig

stderr = Console(stderr=True)

RobotsOpt = typer.Option(30, "--robots", help="swarm size n_robot")
RAvoidOpt = typer.Option(0.1, "--r-avoid", help="collision radius r_avoid (m; collision below 2 r_avoid)")
RSenseOpt = typer.Option(0.4, "--r-sense", help="sensing radius r_sense (m)")
ScalingOpt = typer.Option("area", "--scaling", help="shape scaling: 'area' (same area, default) or 'height' (authors)")
SeedOpt = typer.Option(0, "--seed", help="random seed")
JsonOpt = typer.Option(False, "--json", help="print one JSON document on stdout")
DeviceOpt = typer.Option("cpu", "--device", help="cpu or cuda")


SwarmRobotsOpt = typer.Option(None, "--robots", min=1, help="swarm size n_robot (default 30, or the setting's)")
SwarmRAvoidOpt = typer.Option(None, "--r-avoid", help="collision radius r_avoid (m; default 0.1, or the setting's)")
SwarmRSenseOpt = typer.Option(None, "--r-sense", help="sensing radius r_sense (m; default 0.4, or the setting's)")
SettingOpt = typer.Option(
    "simulation",
    "--setting",
    help="simulation | real-robots (the paper's 8 robots: collision distance 0.5 m, r_sense 0.9 m); sizes keep the density",
)


def swarm_fields(setting: str | None, robots: int | None, r_avoid: float | None, r_sense: float | None) -> dict:
    """The task fields of ``--setting`` (None: none) with the flags given beside it on top."""
    from lamarl.tasks.assembly import SETTINGS

    if setting is not None and setting not in SETTINGS:
        raise ConfigError(f"--setting must be one of {', '.join(SETTINGS)}, got {setting!r}")
    given = {"n_robots": robots, "r_avoid": r_avoid, "r_sense": r_sense}
    return {**SETTINGS.get(setting, {}), **{k: v for k, v in given.items() if v is not None}}


def task_config(
    robots: int | None,
    r_avoid: float | None,
    r_sense: float | None,
    scaling: str,
    setting: str = "simulation",
    **extra,
) -> AssemblyConfig:
    if scaling not in ("area", "height"):
        raise ConfigError(f"--scaling must be 'area' or 'height', got {scaling!r}")
    try:
        return AssemblyConfig(**swarm_fields(setting, robots, r_avoid, r_sense), scaling=scaling, **extra)
    except ValueError as exc:  # pydantic validation error -> one line
        raise ConfigError(f"invalid option {validation_message(exc)}") from None


def set_threads(device: str, threads: int = 1) -> None:
    """1 torch thread on CPU by default (the machine is shared; see the benchmarks). Checks the device
    first, so that a command refuses it before it starts any work or progress display."""
    if resolve_device(device).type == "cpu":
        torch.set_num_threads(threads)


def emit_json(doc: dict) -> None:
    sys.stdout.write(json.dumps(doc, indent=2, default=float) + "\n")


def results_table(title: str, results: list, show_reward: bool = False) -> Table:
    """M1 / M2 as mean (std) and collisions per step, like the paper's Table I."""
    header, rows = result_rows(results, show_reward)
    table = Table(title=title)
    for col in header:
        table.add_column(col, justify="right")
    for row in rows:
        table.add_row(*row)
    return table
