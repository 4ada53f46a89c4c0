"""Target shapes: the 26 letters and "+", images, arrays -> grid cells in metres.

A shape is discretised as in the authors' procedure (docs/authors_code.md#shapes-and-r_avoid): binarise (Otsu), crop to the
dark bounding box, lay a square grid over it, keep the cells that are *fully* inside, take cell centres,
centre them on their mean and scale to metres.

Scaling. The authors scale every image so that the cell centres span 2.2 m vertically
(``scaling="height"``). That leaves thin letters (I, J, L, ...) with too little area for 30 robots at
``r_avoid = 0.1``. The default here, ``scaling="area"``, scales every shape to the same cell area
``n_cell * l_cell**2 = 1.6 m^2`` with cells of about 0.056 m (~500 cells, like the authors' shapes).
1.6 m^2 satisfies the paper's condition ``4 n r^2 <= n_cell l_cell^2`` (1.2 m^2 for 30 robots at 0.1 m)
for every letter, fits the 4.8 m arena under any rotation, and puts the coverage ceiling
``30 pi r^2 / area`` at 0.59, the range of the paper's Table I (M1 = 0.52-0.63).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np

from lamarl.errors import ConfigError, ImageTooCoarse, InfeasibleShape, ShapeError

LETTERS = tuple("ABCDEFGHIJKLMNOPQRSTUVWXYZ")
BUILTIN_SHAPES = LETTERS + ("plus",)
#: the digits, drawn like the letters; no table reports them, so reflection validates on them
DIGITS = tuple("0123456789")
DEFAULT_AREA = 1.6  # m^2 of cells under scaling="area"
DEFAULT_HEIGHT = 2.2  # m, span of cell centres under scaling="height" (authors)
DEFAULT_CELL_SIZE = 0.056  # m, approximate l_cell
Scaling = Literal["area", "height"]


@dataclass(frozen=True)
class Region:
    """A target region discretised into square cells.

    Attributes:
        name: shape name (``"R"``, ``"plus"``, an image file name, ...).
        cells: ``[n_cell, 2]`` cell centres in metres, centred on their mean (the shape frame).
        l_cell: cell side length in metres.
        grid: ``[rows, cols]`` boolean cell mask (row 0 at the top), for drawing.
    """

    name: str
    cells: np.ndarray
    l_cell: float
    grid: np.ndarray = field(repr=False)

    @property
    def n_cell(self) -> int:
        return int(self.cells.shape[0])

    @property
    def area(self) -> float:
        """Cell area ``n_cell * l_cell^2`` in m^2."""
        return self.n_cell * self.l_cell**2

    @property
    def radius(self) -> float:
        """Largest distance from the centre to a cell corner, in metres (bounds the shape under rotation)."""
        return float(np.linalg.norm(self.cells, axis=1).max() + self.l_cell / math.sqrt(2))

    def max_robots(self, r_avoid: float) -> int:
        """Largest swarm that satisfies ``4 n r_avoid^2 <= n_cell l_cell^2``."""
        if not r_avoid > 0:  # nan too
            raise ConfigError(f"r_avoid must be a positive radius (m), got {r_avoid}")
        return int(math.floor(self.area / (4.0 * r_avoid**2) + 1e-9))

    def check_feasible(self, n_robots: int, r_avoid: float) -> None:
        """Raise :class:`InfeasibleShape` when the paper's space condition fails."""
        need = 4.0 * n_robots * r_avoid**2
        if need > self.area + 1e-12:
            raise InfeasibleShape(
                f"shape {self.name!r} is too small for {n_robots} robots at r_avoid={r_avoid:g} m: "
                f"4*n_robot*r_avoid^2 = {need:.3f} m^2 > n_cell*l_cell^2 = {self.n_cell}*{self.l_cell:.4f}^2 = "
                f"{self.area:.3f} m^2; at most {self.max_robots(r_avoid)} robots fit"
            )

    def meanshift_r_avoid(self, n_robots: int) -> float:
        """``r_avoid`` (paper convention, a radius) that makes the shape area equal the robots' disk area.

        Mean-shift's equality ``n_cell l_cell^2 = n_robot * pi * r_avoid^2`` (docs/meanshift.md#equality-condition, whose
        ``r_avoid`` is the collision *distance*, i.e. twice the paper's radius).
        """
        if n_robots < 1:
            raise ConfigError(f"the swarm needs at least one robot, got {n_robots}")
        return math.sqrt(self.area / (n_robots * math.pi))


def otsu_threshold(gray: np.ndarray) -> float:
    """Otsu's threshold of a uint8 grey image (the value maximising between-class variance)."""
    hist = np.bincount(gray.ravel(), minlength=256).astype(np.float64)
    prob = hist / hist.sum()
    omega = np.cumsum(prob)
    mu = np.cumsum(prob * np.arange(256))
    mu_t = mu[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mu_t * omega - mu) ** 2 / (omega * (1.0 - omega))
    between[~np.isfinite(between)] = -1.0
    return float(np.argmax(between))


def _full_cells(mask: np.ndarray, block: float) -> np.ndarray:
    """Boolean ``[rows, cols]`` grid: True where a ``block``-pixel square lies fully inside ``mask``."""
    h, w = mask.shape
    rows, cols = int(h // block), int(w // block)
    if rows == 0 or cols == 0:
        return np.zeros((0, 0), dtype=bool)
    # Centre the grid on the bounding box; integral image gives every block's count in O(1).
    y0 = (h - rows * block) / 2.0
    x0 = (w - cols * block) / 2.0
    ys = np.round(y0 + np.arange(rows + 1) * block).astype(int)
    xs = np.round(x0 + np.arange(cols + 1) * block).astype(int)
    integral = np.zeros((h + 1, w + 1), dtype=np.int64)
    integral[1:, 1:] = mask.astype(np.int64).cumsum(0).cumsum(1)
    total = integral[ys[1:, None], xs[None, 1:]] - integral[ys[:-1, None], xs[None, 1:]]
    total = total - integral[ys[1:, None], xs[None, :-1]] + integral[ys[:-1, None], xs[None, :-1]]
    size = (ys[1:] - ys[:-1])[:, None] * (xs[1:] - xs[:-1])[None, :]
    return (total == size) & (size > 0)


def region_from_mask(
    mask: np.ndarray,
    name: str = "mask",
    *,
    scaling: Scaling = "area",
    area: float = DEFAULT_AREA,
    height: float = DEFAULT_HEIGHT,
    cell_size: float = DEFAULT_CELL_SIZE,
) -> Region:
    """Discretise a boolean image (True = inside, row 0 at the top) into a :class:`Region`.

    ``cell_size`` (metres) sets the resolution: the grid block is chosen so that cells come out about
    this large after scaling; the final ``l_cell`` is adjusted so that the area or height is exact.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ShapeError(f"shape {name!r}: expected a 2-D mask, got shape {mask.shape}")
    if not mask.any():
        raise ShapeError(f"shape {name!r}: the image has no dark (inside) pixel")
    if mask.all():
        raise ShapeError(f"shape {name!r}: the image is dark everywhere; no shape boundary to find")
    if not (cell_size > 0 and area > 0 and height > 0):  # nan too
        raise ShapeError(
            f"shape {name!r}: cell_size, area and height must be positive, got {cell_size}, {area}, {height}"
        )
    rows_any = np.flatnonzero(mask.any(1))
    cols_any = np.flatnonzero(mask.any(0))
    crop = mask[rows_any[0] : rows_any[-1] + 1, cols_any[0] : cols_any[-1] + 1]
    # metres per pixel of the continuous shape, before discretisation
    if scaling == "area":
        m_per_px = math.sqrt(area / crop.sum())
    elif scaling == "height":
        m_per_px = height / crop.shape[0]
    else:
        raise ShapeError(f"unknown scaling {scaling!r}; choose 'area' or 'height'")
    block = cell_size / m_per_px
    if block < 1.0:  # a cell smaller than a pixel
        limit = (
            f"larger than {cell_size**2 * int(crop.sum()):.4g} m^2"
            if scaling == "area"
            else f"higher than {cell_size * crop.shape[0]:.4g} m"
        )
        raise ImageTooCoarse(
            f"shape {name!r}: the image ({crop.shape[1]}x{crop.shape[0]} px) is too coarse for cells of "
            f"{cell_size:g} m in a shape {limit}: give a smaller shape, larger cells or an image of more pixels"
        )
    grid = _full_cells(crop, block)
    if not grid.any():
        raise ShapeError(f"shape {name!r}: no grid cell lies fully inside the shape at cell_size={cell_size} m")
    r_idx, c_idx = np.nonzero(grid)
    # shape frame: x to the right, y up (row 0 is the top of the image)
    pts = np.stack([c_idx.astype(np.float64), -r_idx.astype(np.float64)], axis=1)
    pts -= pts.mean(0)
    if scaling == "area":
        l_cell = math.sqrt(area / len(pts))
    else:
        span = pts[:, 1].max() - pts[:, 1].min()
        l_cell = height / span if span > 0 else cell_size
    l_cell = float(l_cell)  # a plain float whatever numpy produced, so every consumer sees one type
    return Region(name=name, cells=pts * l_cell, l_cell=l_cell, grid=grid)


def region_from_polygon(vertices, name: str = "polygon", *, resolution_px: int = 800, **discretise) -> Region:
    """A shape from polygon vertices ``[(x, y), ...]`` (any units, y up), rasterised then discretised."""
    from PIL import Image, ImageDraw

    pts = np.asarray(vertices, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.isfinite(pts).all():
        raise ShapeError(f"shape {name!r}: a polygon needs at least 3 finite (x, y) vertices")
    span = float((pts.max(0) - pts.min(0)).max())
    if span <= 0:
        raise ShapeError(f"shape {name!r}: the polygon has no extent")
    scale = (resolution_px - 1) / span
    px = (pts - pts.min(0)) * scale
    px[:, 1] = (resolution_px - 1) - px[:, 1]  # image rows grow downwards
    canvas = Image.new("L", (resolution_px, resolution_px), 0)
    ImageDraw.Draw(canvas).polygon([tuple(p) for p in px], fill=255)
    return region_from_mask(np.asarray(canvas) > 127, name, **discretise)


def _glyph_mask(text: str, size_px: int = 600) -> np.ndarray:
    """Render one glyph of DejaVu Sans Bold (shipped inside matplotlib) as a boolean mask."""
    from matplotlib import font_manager
    from PIL import Image, ImageDraw, ImageFont

    font_path = font_manager.findfont(
        font_manager.FontProperties(family="DejaVu Sans", weight="bold"), fallback_to_default=False
    )
    font = ImageFont.truetype(font_path, size_px)
    canvas = Image.new("L", (2 * size_px, 2 * size_px), 255)
    ImageDraw.Draw(canvas).text((size_px // 4, size_px // 4), text, fill=0, font=font)
    return np.asarray(canvas) < 128


def _plus_mask(size_px: int = 600) -> np.ndarray:
    """A Greek cross (Table I's heavy plus): arms one third of the width."""
    mask = np.zeros((size_px, size_px), dtype=bool)
    a, b = size_px // 3, 2 * size_px // 3
    mask[a:b, :] = True
    mask[:, a:b] = True
    return mask


def load_mask(path: str | Path, threshold: float | None = None) -> np.ndarray:
    """Read an image file as a boolean mask, dark = inside (Otsu threshold unless ``threshold`` given)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.exists():
        raise ShapeError(f"shape image {str(path)!r} does not exist")
    if not path.is_file():
        raise ShapeError(f"shape image {str(path)!r} is not a file")
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info:
                # transparent pixels count as background (white)
                rgba = img.convert("RGBA")
                white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                img = Image.alpha_composite(white, rgba)
            if img.mode in ("I", "I;16", "I;16B", "I;16L", "F"):
                # 16/32-bit grey: PIL's convert("L") clips instead of scaling, so rescale by hand
                raw = np.asarray(img, dtype=np.float64)
                full_scale = 65535.0 if img.mode.startswith("I;16") else max(float(raw.max()), 1.0)
                gray = np.round(np.clip(raw / full_scale, 0.0, 1.0) * 255).astype(np.uint8)
            else:
                gray = np.asarray(img.convert("L"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ShapeError(f"{str(path)!r} is not a readable image ({type(exc).__name__}: {exc})") from None
    if gray.size == 0:
        raise ShapeError(f"shape image {str(path)!r} is empty")
    if gray.min() == gray.max():
        kind = "white" if gray.min() >= 128 else "black"
        raise ShapeError(f"shape image {str(path)!r} is uniformly {kind}; it has no shape to assemble")
    t = otsu_threshold(gray) if threshold is None else threshold
    return gray <= t


def _mask_of(name: str) -> tuple[np.ndarray, str]:
    """The mask and label of a built-in shape or an image path."""
    if name == "plus" or name == "+":
        return _plus_mask(), "plus"
    if len(name) == 1 and (name.upper() in LETTERS or name in DIGITS):
        return _glyph_mask(name.upper()), name.upper()
    return load_mask(name), Path(name).name


@lru_cache(maxsize=256)
def _cached_region(name: str, scaling: Scaling, area: float, height: float, cell_size: float) -> Region:
    mask, label = _mask_of(name)
    return region_from_mask(mask, label, scaling=scaling, area=area, height=height, cell_size=cell_size)


def resolvable_area(name: str, cell_size: float) -> float:
    """The largest area (m^2, ``scaling="area"``) at which a shape's image still resolves cells of
    ``cell_size`` metres, a pixel per cell at least (beyond it :func:`region_from_mask` raises
    :class:`ImageTooCoarse`)."""
    return cell_size**2 * int(_mask_of(name)[0].sum())


def get_shape(
    name: str,
    *,
    scaling: Scaling = "area",
    area: float = DEFAULT_AREA,
    height: float = DEFAULT_HEIGHT,
    cell_size: float = DEFAULT_CELL_SIZE,
) -> Region:
    """A built-in shape (``"A"``..``"Z"``, ``"plus"``, the digits ``"0"``..``"9"``) or an image path,
    discretised (cached)."""
    builtin = name in ("plus", "+") or (len(name) == 1 and (name.isalpha() or name in DIGITS))
    if not builtin and not Path(name).exists():
        if Path(name).suffix or "/" in name:  # meant as a file
            raise ShapeError(f"shape image {name!r} does not exist")
        raise ShapeError(
            f"unknown shape {name!r}: neither a built-in shape ({', '.join(BUILTIN_SHAPES)}, or a digit 0-9) nor an "
            "image file"
        )
    key = name if builtin else str(Path(name).resolve())
    return _cached_region(key, scaling, float(area), float(height), float(cell_size))


def parse_shape_list(spec: str) -> list[str]:
    """``"A..Z,plus"`` or ``"R,L,plus"`` -> list of shape names; ``A..Z`` expands letter ranges."""
    names: list[str] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        if ".." in part and len(part) == 4 and part[0].isalpha() and part[3].isalpha():
            lo, hi = part[0].upper(), part[3].upper()
            if lo > hi:
                raise ShapeError(f"empty letter range {part!r}")
            names.extend(chr(c) for c in range(ord(lo), ord(hi) + 1))
        else:
            names.append(part)
    if not names:
        raise ShapeError(f"no shape named in {spec!r}")
    return names
