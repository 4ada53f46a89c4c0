"""Pictures and videos: trajectories coloured by speed (the paper's Fig. 5), GIF/MP4 animations, curves."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

# The headless Agg backend must be chosen before pyplot is imported (E402 below): no display is needed.
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection  # noqa: E402

from lamarl.errors import ConfigError  # noqa: E402


def _draw_cells(ax, cells: np.ndarray, l_cell: float) -> None:
    """Grey squares at the cell centres (axis-aligned: evaluation poses are unrotated)."""
    h = l_cell / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    ax.add_collection(
        PolyCollection(cells[:, None, :] + corners, facecolors="#d9d9d9", edgecolors="white", linewidths=0.3)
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
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_trajectories(
    positions: np.ndarray,
    velocities: np.ndarray,
    segments: Sequence[tuple[int, int, np.ndarray, float, str]],
    path: str | Path,
    r_avoid: float,
    arena_half: float = 2.4,
    title: str = "",
) -> Path:
    """Fig. 5-style panels, one per target shape: trajectories coloured by speed, final disks.

    positions, velocities: ``[T + 1, N, 2]`` of one env; segments: (start, end, cells, l_cell, name).
    """
    n = len(segments)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), dpi=110, squeeze=False)
    speed = np.linalg.norm(velocities, axis=-1)
    vmax = max(float(speed.max()), 1e-6)
    for ax, (start, end, cells, l_cell, name) in zip(axes[0], segments):
        _draw_cells(ax, cells, l_cell)
        seg = positions[start : end + 1]  # [t, N, 2]
        sp = speed[start : end + 1]
        for i in range(seg.shape[1]):
            pts = seg[:, i, :]
            lines = np.stack([pts[:-1], pts[1:]], axis=1)
            lc = LineCollection(lines, cmap="viridis", norm=plt.Normalize(0, vmax), linewidths=0.8)
            lc.set_array(sp[1:, i])
            ax.add_collection(lc)
        _draw_disks(ax, seg[-1], r_avoid, facecolors="none", edgecolors="crimson", linewidths=0.7)
        ax.set_xlim(-arena_half, arena_half)
        ax.set_ylim(-arena_half, arena_half)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(name, fontsize=9)
    sm = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes[0].tolist(), shrink=0.8, label="speed (m/s)")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_assembly_grid(
    rows: Sequence[tuple[str, np.ndarray, np.ndarray]],
    segments: Sequence[tuple[int, int, np.ndarray, float, str]],
    stats: Sequence[Sequence[str]],
    path: str | Path,
    r_avoid: float,
    arena_half: float = 2.4,
    title: str = "",
) -> Path:
    """The paper's Fig. 5: one row per method, one column per shape of the sequential assembly.

    Each panel: the trajectories of that shape's steps coloured by speed (one colour scale for the whole
    figure), the final robot disks (red where the robot collides at the end), a red cross at the midpoint
    of every colliding pair of every step, and the panel's metrics as text (``stats[row][col]``).
    ``rows``: ``(name, positions [T + 1, N, 2], velocities [T + 1, N, 2])``; ``segments`` as in
    :func:`plot_trajectories`."""
    n_rows, n_cols = len(rows), len(segments)
    fig, axes = plt.subplots(
        n_rows, n_cols, figsize=(2.2 * n_cols + 1.0, 2.2 * n_rows + 0.5), dpi=110, squeeze=False, layout="constrained"
    )
    vmax = max(max(float(np.linalg.norm(v, axis=-1).max()) for _, _, v in rows), 1e-6)
    norm = plt.Normalize(0, vmax)
    for r, (name, positions, velocities) in enumerate(rows):
        speed = np.linalg.norm(velocities, axis=-1)
        for c, (start, end, cells, l_cell, shape) in enumerate(segments):
            ax = axes[r, c]
            _draw_cells(ax, cells, l_cell)
            seg, sp = positions[start : end + 1], speed[start : end + 1]
            lines = np.stack([seg[:-1], seg[1:]], axis=2).reshape(-1, 2, 2)  # [(t, robot), 2, 2]
            lc = LineCollection(lines, cmap="viridis", norm=norm, linewidths=0.6)
            lc.set_array(sp[1:].reshape(-1))
            ax.add_collection(lc)
            gap = np.linalg.norm(seg[:, :, None, :] - seg[:, None, :, :], axis=-1)
            t, i, j = np.nonzero(np.triu(gap < 2 * r_avoid, k=1))
            if len(t):
                mid = (seg[t, i] + seg[t, j]) / 2
                ax.scatter(mid[:, 0], mid[:, 1], marker="x", s=5, c="red", linewidths=0.5, alpha=0.35, zorder=3)
            final = seg[-1]
            hit = np.triu(gap[-1] < 2 * r_avoid, k=1)
            colliding = hit.any(0) | hit.any(1)
            _draw_disks(ax, final[~colliding], r_avoid, facecolors="none", edgecolors="black", linewidths=0.6)
            _draw_disks(ax, final[colliding], r_avoid, facecolors="none", edgecolors="red", linewidths=0.9)
            # the first shape shows the entry from the whole arena; the later ones zoom on the shape
            reach = arena_half if c == 0 else float(np.abs(cells).max()) + 0.45
            ax.set_xlim(-reach, reach)
            ax.set_ylim(-reach, reach)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.text(0.02, 0.02, stats[r][c], transform=ax.transAxes, fontsize=6, va="bottom")
            if r == 0:
                ax.set_title(shape, fontsize=9)
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    fig.colorbar(
        plt.cm.ScalarMappable(cmap="viridis", norm=norm), ax=axes.ravel().tolist(), shrink=0.6, label="speed (m/s)"
    )
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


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
        try:
            import imageio_ffmpeg  # noqa: F401 (imported only to see that it is installed)
        except ImportError:
            raise ConfigError("MP4 output needs imageio-ffmpeg: pip install 'lamarl[video]' (or use --gif)") from None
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
    """Learning curves: one panel per metric (its title is the y label), one line per series."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.2), dpi=110, squeeze=False)
    for ax, (ylabel, series) in zip(axes[0], panels.items()):
        for name, ys in series.items():
            ax.plot(xs[: len(ys)], ys, label=name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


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
) -> list[str]:
    """Trajectory panels (one per shape) and an animation of env 0 of the rollouts that made the table.

    ``runs``: ``[(rollout, regions)]``, one rollout per shape (per-shape protocol, the animation shows the
    first) or a single rollout through ``regions`` in turn, ``steps`` each (sequential, the animation shows
    the whole sequence)."""
    pos, vel, segments, frames = [], [], [], []
    offset = 0
    for run, regions in runs:
        p = run.positions[:, 0].cpu().numpy()
        pos.append(p)
        vel.append(run.velocities[:, 0].cpu().numpy())
        for k, region in enumerate(regions):
            segments.append((offset + k * steps, offset + (k + 1) * steps, region.cells, region.l_cell, region.name))
        frames.append([regions[min(t // steps, len(regions) - 1)] for t in range(p.shape[0])])
        offset += p.shape[0]
    written = []
    if png:
        written.append(
            str(
                plot_trajectories(
                    np.concatenate(pos), np.concatenate(vel), segments, png, r_avoid, arena_half=arena_half, title=title
                )
            )
        )
    for video in (gif, mp4):
        if video:
            f = frames[0]
            cells, l_cells = [r.cells for r in f], [r.l_cell for r in f]
            written.append(
                str(
                    animate(
                        pos[0],
                        cells,
                        l_cells,
                        video,
                        r_avoid,
                        arena_half=arena_half,
                        title=title,
                        fps=fps,
                        velocities=vel[0],
                        size=size,
                    )
                )
            )
    return written
