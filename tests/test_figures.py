"""The pictures a user looks at: the demo's one figure with a row per method, Fig. 5's marks, nothing drawn
off the canvas (Fig. 6's y label was), and the MP4 check that refuses before any simulation."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from typing import NamedTuple

import numpy as np
import pytest
from matplotlib.collections import EllipseCollection, PathCollection
from matplotlib.figure import Figure
from PIL import Image
from typer.testing import CliRunner

import lamarl.evaluate
import lamarl.viz
from lamarl.cli import app, main
from lamarl.errors import ConfigError
from lamarl.experiments.prior_ablation import plot_fig6
from lamarl.viz import TrajectoryRow, plot_assembly_grid, plot_curves, require_video_writer

runner = CliRunner()


class Saved(NamedTuple):
    fig: Figure
    off_canvas: list[float]  # see :func:`off_canvas`, measured before saving
    panel_share: float  # the share of the canvas the drawn axes cover


@pytest.fixture
def figures(monkeypatch):
    """The figures the plotting functions save, in order."""
    saved = []
    real = lamarl.viz.save_figure

    def keep(fig, path):
        fig.canvas.draw()  # lay out as savefig would, then look
        axes = [a.get_window_extent() for a in fig.axes if a.axison]
        share = sum(a.width * a.height for a in axes) / (fig.bbox.width * fig.bbox.height)
        saved.append(Saved(fig, off_canvas(fig), share))
        return real(fig, path)

    monkeypatch.setattr(lamarl.viz, "save_figure", keep)
    return saved


def off_canvas(fig) -> list[float]:
    """How far (pixels; left, bottom, right, top) what ``fig`` draws reaches past its canvas, where more
    than a quarter pixel: what a plain savefig cuts off (empty: nothing). Fig. 6's y label of before
    reached 0.6 pixels past the top and the bottom, enough to cut its glyphs."""
    drawn = fig.get_tightbbox(fig.canvas.get_renderer())
    inches = [-drawn.x0, -drawn.y0, drawn.x1 - fig.get_figwidth(), drawn.y1 - fig.get_figheight()]
    over = [x * fig.dpi for x in inches]
    return over if max(over) > 0.25 else []


def square_cells(half: float = 0.5, l_cell: float = 0.1) -> np.ndarray:
    ticks = np.arange(-half + l_cell / 2, half, l_cell)
    return np.stack(np.meshgrid(ticks, ticks), -1).reshape(-1, 2)


def scattered_row(name: str, n_shapes: int, steps: int = 10, n_robots: int = 12, seed: int = 0) -> TrajectoryRow:
    """Robots on a 0.4 m grid wandering a little, no pair ever closer than 2 r_avoid = 0.2 m."""
    rng = np.random.default_rng(seed)
    grid = square_cells(0.8, 0.4)[:n_robots]
    t = steps * n_shapes + 1
    positions = grid[None] + 0.02 * rng.standard_normal((t, n_robots, 2))
    velocities = 0.1 * rng.standard_normal((t, n_robots, 2))
    segments = [(k * steps, (k + 1) * steps, square_cells(), 0.1, f"S{k}") for k in range(n_shapes)]
    return TrajectoryRow(name, positions, velocities, segments, 0.1, ["M1 0.50   M2 10\n0.00 pairs/step"] * n_shapes)


def test_demo_draws_one_figure_with_a_row_per_method_from_its_one_evaluation(tmp_path, monkeypatch, figures):
    calls = []
    real_eval, real_grid = lamarl.evaluate.evaluate_sequence, lamarl.viz.plot_assembly_grid

    def counted(*args, **kwargs):
        calls.append(args[1])
        return real_eval(*args, **kwargs)

    grids = []

    def grid(rows, path, title=""):
        grids.append((rows, path, title))
        return real_grid(rows, path, title=title)

    monkeypatch.setattr(lamarl.evaluate, "evaluate_sequence", counted)
    monkeypatch.setattr(lamarl.viz, "plot_assembly_grid", grid)
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "--out", str(out), "--steps", "5", "--no-gif", "--seed", "3", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    methods = list(doc["methods"])
    assert len(calls) == len(methods)  # the figure reuses the recorded rollouts: no second simulation
    figure = out / "trajectories.png"
    assert doc["figure"] == str(figure) and str(figure) in doc["media"] and figure.is_file()
    for name in methods:  # the per-method files of before are still written
        assert (out / f"{name}_trajectories.png").is_file()
    rows, path, title = next(g for g in grids if g[1] == figure)
    assert len(rows) == len(methods) and rows[0].name == "Mean-shift"
    for row in rows:
        assert [s[-1] for s in row.segments] == list("LAMARL")
        assert all(stat.startswith("M1 ") and "pairs/step" in stat for stat in row.stats)
    assert "L \u2192 A \u2192 M" in title and "5 steps per shape" in title and "seed 3" in title
    assert all(name in title for name in (row.name for row in rows))
    # one row of panels per method: the combined figure is that many per-method figures tall, less the
    # shared title, legend and colour bar
    single = Image.open(out / "meanshift_trajectories.png")
    combined = Image.open(figure)
    assert abs(combined.width - single.width) <= 0.02 * single.width  # the same panels, to a tight crop
    panel_row = (combined.height - single.height) / max(len(methods) - 1, 1)
    if len(methods) > 1:
        assert 0.4 * single.height < panel_row < single.height
    assert all(not saved.off_canvas for saved in figures)


def test_demo_mp4_refuses_before_any_work_when_imageio_ffmpeg_is_missing(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import imageio_ffmpeg now raises ImportError

    def no_simulation(*args, **kwargs):
        raise AssertionError("simulated before refusing")

    monkeypatch.setattr(lamarl.evaluate, "evaluate_sequence", no_simulation)
    out = tmp_path / "demo"
    monkeypatch.setattr(sys, "argv", ["lamarl", "demo", "--mp4", "--steps", "5", "--out", str(out)])
    with pytest.raises(SystemExit) as exit_:
        main()
    err = capsys.readouterr().err
    assert exit_.value.code == 2, err
    assert err.startswith("error: ") and err.count("\n") == 1 and "imageio-ffmpeg" in err, err
    assert not out.exists()


def test_require_video_writer(monkeypatch):
    pytest.importorskip("imageio_ffmpeg")
    require_video_writer()  # installed: nothing to say
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(ConfigError, match=r"lamarl\[video\]"):
        require_video_writer()


def test_grid_marks_the_colliding_pairs_and_the_robots_colliding_at_the_end(tmp_path, figures):
    row = scattered_row("method", 1)
    positions = row.positions.copy()
    positions[-3:, 1] = positions[-3:, 0] + [0.15, 0.0]  # robots 0 and 1 collide in the last 3 steps
    plot_assembly_grid([replace(row, positions=positions)], tmp_path / "grid.png")
    (ax,) = [a for a in figures[0].fig.axes if a.get_title() == "S0"]
    disks = [c for c in ax.collections if isinstance(c, EllipseCollection)]
    red = [c for c in disks if np.allclose(c.get_edgecolor()[0][:3], (1, 0, 0))]
    assert len(red) == 1 and len(red[0].get_offsets()) == 2  # the pair, and no one else
    assert sum(len(c.get_offsets()) for c in disks) == 12  # every robot's final circle
    (crosses,) = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert len(crosses.get_offsets()) == 3  # one per step of the collision
    assert np.allclose(crosses.get_offsets()[-1], positions[-1, 0] + [0.075, 0.0])
    labels = [t.get_text() for t in figures[0].fig.legends[0].get_texts()]
    assert "final position (r_avoid 0.1 m)" in labels and "colliding at the end" in labels
    assert ax.get_xlim() == ax.get_ylim() and ax.get_xlim()[1] < 1.0  # zoomed on the shape, one scale


@pytest.mark.parametrize(
    ("methods", "shapes", "least_share"),
    [(1, 1, 0.15), (1, 6, 1 / 3), (2, 6, 1 / 3), (4, 6, 1 / 3), (1, 27, 1 / 3)],
    ids=["one-panel", "one-row", "demo", "fig5", "wrapped"],
)
def test_grid_layouts_keep_every_label_on_the_canvas_with_little_margin(
    tmp_path, figures, methods, shapes, least_share
):
    rows = [scattered_row(f"method {m}", shapes, seed=m) for m in range(methods)]
    path = plot_assembly_grid(rows, tmp_path / "grid.png", title="a title that says what the figure shows " * 2)
    fig, off, share = figures[0]
    assert not off, off
    panels = [a for a in fig.axes if a.get_title().startswith("S")]
    assert len(panels) == shapes  # titled in the first method's row of each block
    assert sum(1 for a in fig.axes if a.axison and a.get_ylabel().startswith("method")) == methods * math.ceil(
        shapes / 9
    )
    assert share > least_share  # little margin: the demo's PNGs of before gave their panels under a fifth
    assert Image.open(path).size[0] <= round(fig.get_figwidth() * fig.dpi) + 1  # the tight crop added nothing


def test_curves_and_fig6_keep_their_labels_on_the_canvas(tmp_path, figures):
    xs = [100.0, 200.0, 300.0]
    panels = {
        "coverage M1": {"L": [0.4, 0.45, 0.5], "R": [0.41, 0.44, 0.48]},
        "colliding pairs (sum over eval steps and starts)": {"L": [40.0, 20.0, 10.0], "R": [30.0, 20.0, 15.0]},
    }
    plot_curves(xs, panels, tmp_path / "curves.png", "training episode")
    curve = {"episodes": xs, "m2": [150.0, 100.0, 90.0], "converged_at": 200.0}
    for names in (["R"], ["R", "L"], list("ABCDEFGH")):  # one panel, one row (the clipped label), two rows
        doc = {
            "config": {"seeds": [0, 1]},
            "shapes": {n: {"per_seed": [{"lamarl": curve, "no-prior": curve}] * 2} for n in names},
        }
        plot_fig6(doc, tmp_path / "fig6.png")
    assert len(figures) == 4
    for saved in figures:
        assert not saved.off_canvas, saved.off_canvas
    assert len(figures[0].fig.legends) == 1  # one legend for the series, not one per panel
    assert "M2" in figures[-1].fig.get_suptitle() and "lower is more uniform" in figures[-1].fig.get_suptitle()
