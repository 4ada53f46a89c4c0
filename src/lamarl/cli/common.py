"""Options and helpers shared by the commands (task options, run directories, JSON output, tables)."""

from __future__ import annotations

import json
import sys

import torch
import typer
from rich.console import Console
from rich.table import Table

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


def task_config(robots: int, r_avoid: float, r_sense: float, scaling: str, **extra) -> AssemblyConfig:
    if scaling not in ("area", "height"):
        raise ConfigError(f"--scaling must be 'area' or 'height', got {scaling!r}")
    try:
        return AssemblyConfig(n_robots=robots, r_avoid=r_avoid, r_sense=r_sense, scaling=scaling, **extra)
    except ValueError as exc:  # pydantic validation error -> one line
        raise ConfigError(f"invalid option {validation_message(exc)}") from None


def check_shapes(names: list[str], cfg: AssemblyConfig) -> None:
    """Load every shape and check it fits the swarm before any progress bar starts (errors stay one line)."""
    from lamarl.shapes import get_shape

    for name in names:
        region = get_shape(name, scaling=cfg.scaling, area=cfg.area, height=cfg.height, cell_size=cfg.cell_size)
        if cfg.check_feasible:
            region.check_feasible(cfg.n_robots, cfg.r_avoid)


def set_threads(device: str, threads: int = 1) -> None:
    """1 torch thread on CPU by default (the machine is shared; see the benchmarks)."""
    if device == "cpu":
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
