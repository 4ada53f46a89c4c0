"""Options and helpers shared by the commands (task options, run directories, JSON output, tables)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
import typer
from rich import box
from rich.console import Console, Group
from rich.table import Table
from rich.text import Text

from lamarl.device import resolve_device
from lamarl.errors import ConfigError, validation_message
from lamarl.tables import legend, result_rows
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


def _fault_help(name: str, unit: str) -> str:
    from lamarl.faults import FaultConfig

    return f"{FaultConfig.model_fields[name].description}{unit} (lamarl.faults; default: none)"


PositionNoiseOpt = typer.Option(0.0, "--position-noise", min=0, help=_fault_help("position_noise", ", per step"))
VelocityNoiseOpt = typer.Option(0.0, "--velocity-noise", min=0, help=_fault_help("velocity_noise", ", per step"))
SensingDelayOpt = typer.Option(0, "--sensing-delay", min=0, max=1000, help=_fault_help("sensing_delay", ""))
MessageDropOpt = typer.Option(0.0, "--message-drop", min=0, max=0.999, help=_fault_help("message_drop", ", per step"))
ControlPeriodOpt = typer.Option(
    1, "--control-period", min=1, max=1000, help=_fault_help("control_period", " (2: half rate)")
)
ActuationDelayOpt = typer.Option(0, "--actuation-delay", min=0, max=1000, help=_fault_help("actuation_delay", ""))
DeadRobotsOpt = typer.Option(0, "--dead-robots", min=0, help=_fault_help("dead_robots", ", chosen at random"))
DeadAfterOpt = typer.Option(0, "--dead-after", min=0, help=_fault_help("dead_after", ""))


def fault_config(**values):
    """The :class:`~lamarl.faults.FaultConfig` of the fault options (a one-line error for a bad value)."""
    from lamarl.faults import FaultConfig

    try:
        return FaultConfig(**values)
    except ValueError as exc:
        raise ConfigError(f"invalid fault {validation_message(exc)}") from None


def shapes_option(default: str | None, what: str = "target shapes") -> typer.models.OptionInfo:
    """``--shapes R,L`` and ``--shape R --shape L``, one meaning on every command: each value is a comma list
    (``A..Z`` expands; image files allowed), and repeated values append."""
    return typer.Option(
        [default] if default else None,
        "--shapes",
        "--shape",
        help=f"{what}: a comma list (A..Z expands, image files allowed), or the option repeated",
    )


def shape_names(values: list[str] | None) -> list[str]:
    """The shapes of a :func:`shapes_option` (its values joined, then expanded)."""
    from lamarl.shapes import parse_shape_list

    return parse_shape_list(",".join(values or ()))


def parse_set(items: list[str]) -> tuple[dict, dict]:
    """``--set key=value`` pairs -> (TrainConfig fields, task fields); values are JSON or plain strings."""
    top, task = {}, {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key.startswith("task."):
            task[key[5:]] = value
        else:
            top[key] = value
    return top, task


def check_media(png: Path | None, gif: Path | None, mp4: Path | None) -> None:
    """``--png`` / ``--gif`` / ``--mp4`` checked before the run whose table they would otherwise lose: the
    suffix, the path, and the MP4 writer (the ``video`` extra)."""
    from lamarl.errors import check_output

    for path, flag, suffix in ((png, "--png", ".png"), (gif, "--gif", ".gif"), (mp4, "--mp4", ".mp4")):
        if path is None:
            continue
        if path.suffix.lower() != suffix:
            raise ConfigError(f"{flag} path must end in {suffix}, got {path.name!r}")
        check_output(path, flag)
    if mp4 is not None:
        from lamarl.viz import require_video_writer

        require_video_writer()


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


def results_table(title: str, results: list, show_reward: bool = False) -> Group:
    """M1 / M2 as mean (std) and collisions per step, like the paper's Table I, within 80 columns: short
    headers, each mean above its (std), no vertical rules; the legend below it."""
    header, rows = result_rows(results, show_reward, terminal=True)
    table = Table(title=title, box=box.SIMPLE_HEAD, show_edge=False, collapse_padding=True, pad_edge=False)
    for col in header:
        table.add_column(col, justify="right", no_wrap=True)
    for row in rows:
        table.add_row(*row)
    return Group(table, Text(legend(results), style="dim"))
