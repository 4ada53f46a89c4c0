"""Pictures and videos: trajectories coloured by speed (the paper's Fig. 5), GIF/MP4 animations, curves."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

# The headless Agg backend must be chosen before pyplot is imported (E402 below): no display is needed.
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from lamarl.errors import ConfigError  # noqa: E402


def _draw_cells(ax, cells: np.ndarray, l_cell: float, colour: str = "#d9d9d9") -> None:
    """Squares at the cell centres (axis-aligned: evaluation poses are unrotated)."""
    h = l_cell / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    ax.add_collection(
        PolyCollection(cells[:, None, :] + corners, facecolors=colour, edgecolors="white", linewidths=0.3)
    )


def _draw_disks(ax, centres: np.ndarray, radius: float, **style) -> None:
    d = np.full(len(centres), 2 * radius)
    ax.add_collection(
        EllipseCollection(
            d, d, np.zeros(len(centres)), units="xy", offsets=centres, offset_transform=ax.transData, **style
        )
    )


def render_region(region, path: str | Path, r_avoid: float | None = None, n_robots: int | None = None) -> Path:
    """PNG of a discretised shape with its cell grid (``lamarl shapes render``)."""
    fig, ax = plt.subplots(figsize=(4, 4), dpi=120)
    _draw_cells(ax, region.cells, region.l_cell)
    lim = region.radius + 0.1
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    title = f"{region.name}: {region.n_cell} cells, l_cell={region.l_cell:.3f} m, area={region.area:.2f} m²"
    if r_avoid is not None and n_robots is not None:
        title += f"\nmax robots at r_avoid={r_avoid:g}: {region.max_robots(r_avoid)}"
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def fit_width(text: str, fig, fontsize: float) -> str:
    """``text`` broken into lines no wider than ``fig`` (a character is about 0.6 em wide): a figure-wide
    title or legend title of a narrow figure otherwise runs off its sides."""
    return textwrap.fill(text, max(20, int(fig.get_figwidth() * 72 / (0.6 * fontsize))))


def save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` as a PNG (its folder made) and free it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight", pad_inches=0.04)  # nothing drawn outside the canvas is cut off
    plt.close(fig)
    return path


#: (start, end, cells [C, 2], l_cell, name): the steps ``start + 1 .. end`` of a recording aimed at one shape
Segment = tuple[int, int, np.ndarray, float, str]
#: the target cells' fill: a warm tone the viridis curves and the black circles stand out from
CELL_COLOUR = "#f6cfa3"
#: panels per figure row; a longer list of shapes wraps (``lamarl eval --png`` on A..Z)
MAX_COLUMNS = 9


@dataclass(frozen=True)
class TrajectoryRow:
    """One method's recording of env 0 for :func:`plot_assembly_grid`: ``positions`` and ``velocities``
    ``[T + 1, N, 2]`` (metres, m/s), a segment and a metrics line (``""``: none) per panel."""

    name: str
    positions: np.ndarray
    velocities: np.ndarray
    segments: list[Segment]
    r_avoid: float
    stats: list[str]


def trajectory_row(name: str, runs, steps: int, r_avoid: float, results=None) -> TrajectoryRow:
    """A row from ``runs``: ``[(rollout, regions)]``, one rollout per shape (per-shape protocol) or a single
    rollout through ``regions`` in turn, ``steps`` each (sequential); ``results``: the evaluation's
    ``ShapeResult`` per shape, printed under its panel."""
    positions, velocities, segments = [], [], []
    offset = 0
    for run, regions in runs:
        positions.append(run.positions[:, 0].cpu().numpy())
        velocities.append(run.velocities[:, 0].cpu().numpy())
        for k, region in enumerate(regions):
            segments.append((offset + k * steps, offset + (k + 1) * steps, region.cells, region.l_cell, region.name))
        offset += positions[-1].shape[0]
    stats = [_panel_stats(r) for r in results] if results is not None else [""] * len(segments)
    return TrajectoryRow(name, np.concatenate(positions), np.concatenate(velocities), segments, r_avoid, stats)


def _panel_stats(result) -> str:
    """A panel's metrics: M1, M2 and colliding pairs per step of one shape (a ``ShapeResult``)."""
    return f"M1 {result.m1_mean:.2f}   M2 {result.m2_mean:.0f}\n{result.collisions_per_step:.2f} pairs/step"


def assembly_title(
    methods: Sequence[str], shapes: Sequence[str], steps: int, *, sequential: bool, seed: int | None = None
) -> str:
    """What a grid shows, in words: the methods, the shapes and how they follow, the steps and the seed."""
    order = " \u2192 ".join(shapes) + " in sequence" if sequential else ", ".join(shapes) + ", each from a fresh start"
    return f"{' vs '.join(methods)}: {order}, {steps} steps per shape" + ("" if seed is None else f", seed {seed}")


def _collisions(seg: np.ndarray, r_avoid: float) -> tuple[np.ndarray, np.ndarray]:
    """Midpoints ``[K, 2]`` of the pairs closer than ``2 r_avoid`` at every step of ``seg`` ``[t, N, 2]``, and
    which robots collide at its last step ``[N]`` (a k-d tree per step: no ``N x N`` arrays for big swarms)."""
    from scipy.spatial import cKDTree

    mids, pairs = [np.zeros((0, 2))], np.zeros((0, 2), dtype=int)
    for pts in seg:
        pairs = cKDTree(pts).query_pairs(2 * r_avoid, output_type="ndarray")
        mids.append((pts[pairs[:, 0]] + pts[pairs[:, 1]]) / 2)
    colliding = np.zeros(seg.shape[1], dtype=bool)
    colliding[pairs.ravel()] = True
    return np.concatenate(mids), colliding


def _reach(rows: Sequence[TrajectoryRow], k: int) -> float:
    """Half-width of panel ``k``'s view (m): its cells and every robot's disk, of every row."""
    extent = []
    for row in rows:
        start, end, cells, l_cell, _ = row.segments[k]
        extent += [
            float(np.abs(cells).max()) + l_cell,
            float(np.abs(row.positions[start : end + 1]).max()) + row.r_avoid,
        ]
    return max(extent) + 0.05


def plot_assembly_grid(rows: Sequence[TrajectoryRow], path: str | Path, title: str = "") -> Path:
    """The paper's Fig. 5: one row per method, one panel per shape (wrapped after :data:`MAX_COLUMNS`,
    the methods of a shape kept together), every row with the same shapes.

    A panel shows its shape's cells, the steps of that shape as trajectories coloured by speed (one scale
    for the figure), a red cross at the midpoint of every colliding pair of every step, the final positions
    as circles of radius r_avoid (red where the robot collides at the end) and the metrics line under it.
    The panels of a shape share one view in metres, ticked on the lowest one."""
    n_methods, n_shapes = len(rows), len(rows[0].segments)
    n_cols = min(n_shapes, MAX_COLUMNS)
    blocks = -(-n_shapes // n_cols)
    legend_cols = 4 if n_cols >= 4 else 2  # a row of 4 entries is about 7 inches wide
    fig, axes = plt.subplots(
        blocks * n_methods,
        n_cols,
        figsize=(max(1.55 * n_cols + 1.1, 4.2), 1.85 * blocks * n_methods + (0.9 if legend_cols == 4 else 1.3)),
        dpi=150,
        squeeze=False,
        layout="constrained",
    )
    vmax = max(max(float(np.linalg.norm(row.velocities, axis=-1).max()) for row in rows), 1e-6)
    norm = plt.Normalize(0, vmax)
    reach = [_reach(rows, k) for k in range(n_shapes)]
    drawn = np.zeros(axes.shape, dtype=bool)
    for m, row in enumerate(rows):
        speed = np.linalg.norm(row.velocities, axis=-1)
        for k, (start, end, cells, l_cell, shape) in enumerate(row.segments):
            at = ((k // n_cols) * n_methods + m, k % n_cols)
            ax, drawn[at] = axes[at], True
            _draw_cells(ax, cells, l_cell, CELL_COLOUR)
            seg = row.positions[start : end + 1]
            lines = np.stack([seg[:-1], seg[1:]], axis=2).reshape(-1, 2, 2)  # [(t, robot), 2, 2]
            lc = LineCollection(lines, cmap="viridis", norm=norm, linewidths=0.5, alpha=0.85)
            lc.set_array(speed[start + 1 : end + 1].reshape(-1))
            ax.add_collection(lc)
            mids, colliding = _collisions(seg[1:], row.r_avoid)
            ax.scatter(mids[:, 0], mids[:, 1], marker="x", s=6, c="red", linewidths=0.5, alpha=0.4, zorder=3)
            _draw_disks(ax, seg[-1][~colliding], row.r_avoid, facecolors="none", edgecolors="black", linewidths=0.5)
            _draw_disks(ax, seg[-1][colliding], row.r_avoid, facecolors="none", edgecolors="red", linewidths=0.9)
            ax.set_xlim(-reach[k], reach[k])
            ax.set_ylim(-reach[k], reach[k])
            ax.set_aspect("equal")
            ax.xaxis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 5, 10]))
            ax.yaxis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 5, 10]))
            ax.tick_params(labelsize=6.5, length=2, pad=1, labelleft=False, labelbottom=m == n_methods - 1)
            ax.set_xlabel(row.stats[k], fontsize=7, labelpad=2)
            if m == 0:
                ax.set_title(shape, fontsize=9, pad=3)
            if k % n_cols == 0:
                ax.set_ylabel(row.name, fontsize=9)
    for ax in axes[~drawn]:
        ax.axis("off")
    bar = fig.colorbar(plt.cm.ScalarMappable(cmap="viridis", norm=norm), ax=axes, shrink=0.9, aspect=25, pad=0.01)
    bar.set_label("speed (m/s)", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    r_avoid = " / ".join(dict.fromkeys(f"{row.r_avoid:g}" for row in rows))
    legend = [
        Patch(facecolor=CELL_COLOUR, label="target cells"),
        Line2D([], [], ls="none", marker="o", mfc="none", mec="black", label=f"final position (r_avoid {r_avoid} m)"),
        Line2D([], [], ls="none", marker="o", mfc="none", mec="red", label="colliding at the end"),
        Line2D([], [], ls="none", marker="x", mec="red", label="colliding pair (any step)"),
    ]
    scale = fit_width("axes in metres, x and y to one scale; the panels of a shape share its view", fig, 7)
    fig.legend(
        handles=legend,
        loc="outside lower center",
        ncols=legend_cols,
        fontsize=7,
        title=scale,
        title_fontsize=7,
    )
    if title:
        fig.suptitle(fit_width(title, fig, 9), fontsize=9)
    return save_figure(fig, path)


def animate(
    positions: np.ndarray,
    cells_per_frame: Sequence[np.ndarray],
    l_cell_per_frame: Sequence[float],
    path: str | Path,
    r_avoid: float,
    arena_half: float = 2.4,
    every: int = 5,
    fps: float = 15,
    title: str = "",
    velocities: np.ndarray | None = None,
    size: int = 480,
    trail: int = 30,
) -> Path:
    """GIF (imageio) or MP4 (imageio-ffmpeg, which ships its own ffmpeg) of one env; ``positions``
    ``[T + 1, N, 2]``. Every ``every``-th simulation step becomes a frame, shown for ``1 / fps`` seconds,
    ``size`` x ``size`` pixels (an odd size is rounded up: H.264 wants even sides). With ``velocities``,
    each robot draws the last ``trail`` steps of its path coloured by speed, as the paper's figures do."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ConfigError(f"video path must end in .gif or .mp4, got {path.name!r}")
    if path.suffix.lower() == ".mp4":
        require_video_writer()
    if size < 64:
        raise ConfigError(f"video size must be at least 64 pixels, got {size}")
    size += size % 2
    speed = np.linalg.norm(velocities, axis=-1) if velocities is not None else None
    norm = plt.Normalize(0, max(float(speed.max()), 1e-6)) if speed is not None else None
    frames = []
    fig = plt.figure(figsize=(size / 100, size / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    for t in range(0, positions.shape[0], every):
        ax.clear()
        _draw_cells(ax, cells_per_frame[t], l_cell_per_frame[t])
        if speed is not None and t > 0:
            start = max(0, t - trail)
            seg = positions[start : t + 1]
            lines = np.stack([seg[:-1], seg[1:]], axis=2).reshape(-1, 2, 2)
            lc = LineCollection(lines, cmap="viridis", norm=norm, linewidths=1.0)
            lc.set_array(speed[start + 1 : t + 1].reshape(-1))
            ax.add_collection(lc)
        _draw_disks(ax, positions[t], r_avoid, facecolors="tab:blue", alpha=0.8)
        ax.set_xlim(-arena_half, arena_half)
        ax.set_ylim(-arena_half, arena_half)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.text(0.02, 0.97, f"{title} t={t}", transform=ax.transAxes, fontsize=8, va="top")
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)  # imageio's pillow plugin: milliseconds
    else:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=2)
    return path


def plot_curves(
    xs: Sequence[float], panels: dict[str, dict[str, Sequence[float]]], path: str | Path, xlabel: str
) -> Path:
    """Learning curves: one panel per metric, one line per series, one legend for the figure. A metric's
    name is its panel's title, wrapped to the panel: as a y label, a long one ran off the figure."""
    fig, axes = plt.subplots(
        1, len(panels), figsize=(3.4 * len(panels), 2.8), dpi=150, squeeze=False, layout="constrained"
    )
    handles: dict[str, Line2D] = {}
    for ax, (metric, series) in zip(axes[0], panels.items()):
        for name, ys in series.items():
            (handles[name],) = ax.plot(xs[: len(ys)], ys, label=name)
        ax.set_title(textwrap.fill(metric, 38), fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    fig.legend(handles=list(handles.values()), loc="outside right upper", fontsize=8, frameon=False)
    return save_figure(fig, path)


def require_video_writer() -> None:
    """Refuse MP4 output when the optional imageio-ffmpeg is missing: a command calls this before any work,
    so that a missing extra costs no simulation."""
    try:
        import imageio_ffmpeg  # noqa: F401 (imported only to see that it is installed)
    except ImportError:
        raise ConfigError("MP4 output needs imageio-ffmpeg: pip install 'lamarl[video]' (or use --gif)") from None


def write_media(
    runs,
    steps: int,
    r_avoid: float,
    *,
    png: Path | None,
    gif: Path | None,
    mp4: Path | None,
    title: str,
    fps: float = 15,
    size: int = 480,
    arena_half: float = 2.4,
    results=None,
    seed: int | None = None,
) -> list[str]:
    """Trajectory panels (one per shape, :func:`plot_assembly_grid` with one row) and an animation of env 0
    of the rollouts that made the table.

    ``runs``: ``[(rollout, regions)]``, one rollout per shape (per-shape protocol, the animation shows the
    first) or a single rollout through ``regions`` in turn, ``steps`` each (sequential, the animation shows
    the whole sequence). ``results``: the table's ``ShapeResult`` per shape, printed under the panels;
    ``seed``: named in the figure's title."""
    written = []
    if png:
        row = trajectory_row(title, runs, steps, r_avoid, results)
        names = [segment[-1] for segment in row.segments]
        caption = assembly_title([title], names, steps, sequential=len(runs) == 1, seed=seed)
        written.append(str(plot_assembly_grid([row], png, title=caption)))
    run, regions = runs[0]
    positions = run.positions[:, 0].cpu().numpy()
    frames = [regions[min(t // steps, len(regions) - 1)] for t in range(positions.shape[0])]
    for video in (gif, mp4):
        if video:
            written.append(
                str(
                    animate(
                        positions,
                        [r.cells for r in frames],
                        [r.l_cell for r in frames],
                        video,
                        r_avoid,
                        arena_half=arena_half,
                        title=title,
                        fps=fps,
                        velocities=run.velocities[:, 0].cpu().numpy(),
                        size=size,
                    )
                )
            )
    return written
