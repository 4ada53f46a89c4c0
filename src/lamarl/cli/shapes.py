"""``lamarl shapes list|info|render``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from lamarl.cli.common import JsonOpt, RAvoidOpt, RobotsOpt, ScalingOpt, emit_json
from lamarl.shapes import BUILTIN_SHAPES, get_shape

shapes_app = typer.Typer(help="Target shapes: built-in letters A-Z and 'plus', or any PNG/JPG (dark = inside).")
CellOpt = typer.Option(0.056, "--cell-size", help="approximate cell side l_cell (m)")


def _info(name: str, r_avoid: float, robots: int, scaling: str, cell_size: float) -> dict:
    region = get_shape(name, scaling=scaling, cell_size=cell_size)
    return {
        "shape": region.name,
        "n_cell": region.n_cell,
        "l_cell": region.l_cell,
        "area": region.area,
        "radius": region.radius,
        "r_avoid": r_avoid,
        "max_robots": region.max_robots(r_avoid),
        "feasible_for": {"n_robots": robots, "ok": region.max_robots(r_avoid) >= robots},
        "meanshift_r_avoid": region.meanshift_r_avoid(robots),
        "scaling": scaling,
    }


@shapes_app.command("list")
def list_shapes(
    r_avoid: float = RAvoidOpt,
    robots: int = RobotsOpt,
    scaling: str = ScalingOpt,
    cell_size: float = CellOpt,
    json_out: bool = JsonOpt,
) -> None:
    """List the built-in shapes with their cell counts and capacity."""
    infos = [_info(n, r_avoid, robots, scaling, cell_size) for n in BUILTIN_SHAPES]
    if json_out:
        emit_json({"shapes": infos})
        return
    table = Table(title=f"built-in shapes (scaling={scaling}, r_avoid={r_avoid:g} m)")
    for col in ("shape", "n_cell", "l_cell (m)", "area (m²)", "max robots", "Mean-shift r_avoid"):
        table.add_column(col, justify="right")
    for i in infos:
        table.add_row(
            i["shape"],
            str(i["n_cell"]),
            f"{i['l_cell']:.4f}",
            f"{i['area']:.3f}",
            str(i["max_robots"]),
            f"{i['meanshift_r_avoid']:.3f}",
        )
    Console().print(table)


@shapes_app.command("info")
def info(
    shape: str = typer.Argument(..., help="A..Z, plus, or an image path"),
    r_avoid: float = RAvoidOpt,
    robots: int = RobotsOpt,
    scaling: str = ScalingOpt,
    cell_size: float = CellOpt,
    json_out: bool = JsonOpt,
) -> None:
    """n_cell, l_cell, area and the largest swarm that fits (4 n r_avoid² <= n_cell l_cell²)."""
    data = _info(shape, r_avoid, robots, scaling, cell_size)
    if json_out:
        emit_json(data)
        return
    for key, value in data.items():
        typer.echo(f"{key}: {value}")


@shapes_app.command("render")
def render(
    shape: str = typer.Argument(..., help="A..Z, plus, or an image path"),
    out: Path = typer.Option(..., "-o", "--out", help="output PNG"),
    r_avoid: float = RAvoidOpt,
    robots: int = RobotsOpt,
    scaling: str = ScalingOpt,
    cell_size: float = CellOpt,
    json_out: bool = JsonOpt,
) -> None:
    """Draw the discretised shape (cells) to a PNG."""
    from lamarl.errors import check_output
    from lamarl.viz import render_region

    check_output(out, "-o/--out")
    data = _info(shape, r_avoid, robots, scaling, cell_size)
    region = get_shape(shape, scaling=scaling, cell_size=cell_size)
    render_region(region, out, r_avoid=r_avoid, n_robots=robots)
    if json_out:
        emit_json({**data, "png": str(out)})
        return
    typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(shapes_app, name="shapes")
