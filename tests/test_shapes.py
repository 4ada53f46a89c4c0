"""Target shapes: built-in letters, images, masks -> cells in metres (lamarl.shapes)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image, ImageDraw

from lamarl.errors import InfeasibleShape, LamarlError, ShapeError
from lamarl.shapes import (
    BUILTIN_SHAPES,
    LETTERS,
    get_shape,
    load_mask,
    otsu_threshold,
    parse_shape_list,
    region_from_mask,
)


# ---------------------------------------------------------------------------------------------- built-ins
def test_builtin_names_are_26_letters_and_plus():
    assert LETTERS == tuple("ABCDEFGHIJKLMNOPQRSTUVWXYZ")
    assert BUILTIN_SHAPES == LETTERS + ("plus",)


@pytest.mark.parametrize("name", BUILTIN_SHAPES)
def test_builtin_shape_default_scaling(name):
    region = get_shape(name)
    assert region.name == name
    # measured 413 (W) .. 500 (plus) cells
    assert 350 <= region.n_cell <= 600
    assert region.cells.shape == (region.n_cell, 2)
    assert np.isfinite(region.cells).all()
    # default scaling="area": n_cell * l_cell^2 == 1.6 m^2 exactly (up to float rounding)
    assert region.area == pytest.approx(1.6, abs=1e-9)
    assert region.n_cell * region.l_cell**2 == pytest.approx(1.6, abs=1e-9)
    # cells are centred on their mean (the shape frame)
    np.testing.assert_allclose(region.cells.mean(0), 0.0, atol=1e-9)
    # cell centres lie on a square lattice of pitch l_cell
    offsets = (region.cells - region.cells[0]) / region.l_cell
    np.testing.assert_allclose(offsets, np.round(offsets), atol=1e-6)
    # fits in the 4.8 m arena under any rotation, 30 robots at r_avoid=0.1 fit (need 1.2 m^2 <= 1.6)
    assert region.radius < 2.4
    region.check_feasible(30, 0.1)  # must not raise
    assert region.max_robots(0.1) >= 30
    # the grid mask agrees with the cell list
    assert region.grid.dtype == bool and int(region.grid.sum()) == region.n_cell


def test_radius_bounds_every_cell_corner():
    region = get_shape("R")
    corners = region.cells[:, None, :] + region.l_cell / 2 * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    assert np.linalg.norm(corners, axis=-1).max() <= region.radius + 1e-9


def test_lowercase_letter_and_plus_sign_aliases():
    assert get_shape("r").name == "R"
    np.testing.assert_array_equal(get_shape("r").cells, get_shape("R").cells)
    np.testing.assert_array_equal(get_shape("+").cells, get_shape("plus").cells)


def test_letters_are_distinct_shapes():
    grids = {name: get_shape(name).grid for name in BUILTIN_SHAPES}
    assert len({(g.shape, g.tobytes()) for g in grids.values()}) == len(BUILTIN_SHAPES)
    # O has a hole at its centre, the plus is solid there
    assert np.linalg.norm(get_shape("O").cells, axis=1).min() > 0.2
    assert np.linalg.norm(get_shape("plus").cells, axis=1).min() < get_shape("plus").l_cell


def test_max_robots_hand_computed():
    # floor(1.6 / (4 * 0.1^2)) = 40 ; floor(1.6 / (4 * 0.05^2)) = 160
    region = get_shape("R")
    assert region.max_robots(0.1) == 40
    assert region.max_robots(0.05) == 160
    region.check_feasible(40, 0.1)
    with pytest.raises(InfeasibleShape):
        region.check_feasible(41, 0.1)


def test_infeasible_message_names_shape_and_max_robots():
    with pytest.raises(InfeasibleShape) as exc:
        get_shape("R").check_feasible(200, 0.1)
    msg = str(exc.value)
    assert "'R'" in msg
    assert "200 robots" in msg
    assert "at most 40 robots" in msg
    assert isinstance(exc.value, LamarlError)


def test_height_scaling_gives_2_2_m_cell_centre_span():
    for name in ("R", "I", "plus"):
        region = get_shape(name, scaling="height")
        ys = region.cells[:, 1]
        assert ys.max() - ys.min() == pytest.approx(2.2, abs=1e-9)
    # thin letters get less area under the authors' height scaling: I cannot hold 40 robots at 0.1
    assert get_shape("I", scaling="height").area < get_shape("I").area


def test_meanshift_r_avoid_equality():
    region = get_shape("R")
    for n in (10, 30, 50):
        r = region.meanshift_r_avoid(n)
        assert region.n_cell * region.l_cell**2 == pytest.approx(n * math.pi * r**2, rel=1e-12)
    # sqrt(1.6 / (30 pi)) = 0.130294...
    assert region.meanshift_r_avoid(30) == pytest.approx(0.130294, abs=1e-6)


# ---------------------------------------------------------------------------------------------- masks
def test_region_from_mask_rectangle_hand_computed():
    mask = np.zeros((100, 200), dtype=bool)
    mask[20:80, 40:160] = True  # crop: 60 rows x 120 cols = 7200 px
    region = region_from_mask(mask, "rect", area=1.0, cell_size=0.1)
    # m/px = sqrt(1/7200); block = 0.1 / m_px = 8.485 px -> 60 // 8.485 = 7 rows, 120 // 8.485 = 14 cols
    assert region.grid.shape == (7, 14)
    assert region.grid.all()
    assert region.n_cell == 98
    assert region.l_cell == pytest.approx(math.sqrt(1.0 / 98))
    assert region.name == "rect"
    xs, ys = region.cells[:, 0], region.cells[:, 1]
    assert xs.max() - xs.min() == pytest.approx(13 * region.l_cell)
    assert ys.max() - ys.min() == pytest.approx(6 * region.l_cell)
    np.testing.assert_allclose(region.cells.mean(0), 0.0, atol=1e-12)


def test_region_from_mask_orientation_x_right_y_up():
    # A "Gamma": full-width bar on the top rows, vertical bar on the left columns.
    mask = np.zeros((120, 120), dtype=bool)
    mask[10:40, 10:110] = True  # top bar
    mask[10:110, 10:40] = True  # left bar
    region = region_from_mask(mask, "gamma", area=1.0, cell_size=0.1)
    xs, ys = region.cells[:, 0], region.cells[:, 1]
    top = ys > ys.max() - 1e-9
    bottom = ys < ys.min() + 1e-9
    # the top row is the wide bar (image row 0 is up), the bottom row is the narrow left stem
    assert top.sum() > bottom.sum()
    assert (xs[bottom] < 0).all()
    assert xs[top].max() > 0


def test_region_from_mask_height_scaling():
    mask = np.zeros((50, 50), dtype=bool)
    mask[5:45, 10:30] = True
    region = region_from_mask(mask, "bar", scaling="height", height=1.0, cell_size=0.1)
    ys = region.cells[:, 1]
    assert ys.max() - ys.min() == pytest.approx(1.0)


def test_region_from_mask_rejects_bad_input():
    with pytest.raises(ShapeError, match="2-D"):
        region_from_mask(np.ones((4, 4, 3), dtype=bool))
    with pytest.raises(ShapeError, match="no dark"):
        region_from_mask(np.zeros((10, 10), dtype=bool), "empty")
    with pytest.raises(ShapeError, match="dark everywhere"):
        region_from_mask(np.ones((10, 10), dtype=bool), "full")
    mask = np.zeros((100, 100), dtype=bool)
    mask[10:90, 10:90] = True
    with pytest.raises(ShapeError, match="scaling"):
        region_from_mask(mask, scaling="width")
    with pytest.raises(ShapeError, match="positive"):
        region_from_mask(mask, cell_size=0.0)


def test_region_from_mask_too_coarse_image():
    mask = np.zeros((5, 5), dtype=bool)
    mask[1:4, 1:4] = True  # 9 px for 1.6 m^2: 0.42 m per pixel, cells of 0.056 m would be 0.13 px
    with pytest.raises(ShapeError, match="too coarse"):
        region_from_mask(mask, "tiny")


# ---------------------------------------------------------------------------------------------- images
def _square_png(size=200, lo=50, hi=150, mode="L"):
    img = Image.new(mode, (size, size), 255 if mode == "L" else (255, 255, 255))
    ImageDraw.Draw(img).rectangle([lo, lo, hi - 1, hi - 1], fill=0 if mode == "L" else (0, 0, 0))
    return img


def test_png_black_square_on_white(tmp_png):
    path = tmp_png(_square_png())
    region = get_shape(str(path))
    # crop 100x100 px; m/px = sqrt(1.6/1e4) = 0.01265; block = 0.056/0.01265 = 4.427 px -> 22 x 22 cells
    assert region.name == "shape.png"
    assert region.grid.shape == (22, 22) and region.grid.all()
    assert region.n_cell == 484
    assert region.area == pytest.approx(1.6)
    assert region.l_cell == pytest.approx(math.sqrt(1.6 / 484))
    xs, ys = region.cells[:, 0], region.cells[:, 1]
    assert xs.max() - xs.min() == pytest.approx(21 * region.l_cell)
    assert ys.max() - ys.min() == pytest.approx(21 * region.l_cell)


def test_png_rgb_and_transparent_background(tmp_png):
    rgb = get_shape(str(tmp_png(_square_png(mode="RGB"), "rgb.png")))
    assert rgb.n_cell == 484
    # transparent background, opaque black square: transparency counts as white
    img = Image.new("RGBA", (200, 200), (0, 0, 0, 0))
    ImageDraw.Draw(img).rectangle([50, 50, 149, 149], fill=(0, 0, 0, 255))
    rgba = get_shape(str(tmp_png(img, "rgba.png")))
    assert rgba.n_cell == 484


def test_load_mask_dark_is_inside(tmp_png):
    mask = load_mask(tmp_png(_square_png()))
    assert mask.shape == (200, 200)
    assert mask[50:150, 50:150].all()
    assert mask.sum() == 100 * 100


def test_missing_file(tmp_path):
    path = tmp_path / "nope.png"
    with pytest.raises(ShapeError, match="does not exist") as exc:
        get_shape(str(path))
    assert "nope.png" in str(exc.value)


def test_directory_is_not_a_shape(tmp_path):
    with pytest.raises(ShapeError, match="not a file"):
        load_mask(tmp_path)


def test_text_file_named_png(tmp_path):
    path = tmp_path / "fake.png"
    path.write_text("this is not an image\n")
    with pytest.raises(ShapeError, match="not a readable image") as exc:
        get_shape(str(path))
    assert "fake.png" in str(exc.value)


@pytest.mark.parametrize("value,kind", [(255, "white"), (0, "black")])
def test_uniform_image(tmp_png, value, kind):
    path = tmp_png(Image.new("L", (64, 64), value), f"{kind}.png")
    with pytest.raises(ShapeError, match=f"uniformly {kind}"):
        get_shape(str(path))


def test_shape_too_thin_for_any_full_cell(tmp_png):
    img = Image.new("L", (300, 300), 255)
    ImageDraw.Draw(img).line([(10, 10), (290, 290)], fill=0, width=3)  # 3-px diagonal stroke
    path = tmp_png(img, "stroke.png")
    # height scaling: 2.2 m over ~283 px -> 0.056 m cells are ~7 px blocks, none fits in the stroke
    with pytest.raises(ShapeError, match="no grid cell lies fully inside") as exc:
        get_shape(str(path), scaling="height")
    assert "stroke.png" in str(exc.value)


# ---------------------------------------------------------------------------------------------- helpers
def test_parse_shape_list():
    assert parse_shape_list("A..C,plus") == ["A", "B", "C", "plus"]
    assert parse_shape_list(" R , L ,plus") == ["R", "L", "plus"]
    assert parse_shape_list("A..Z") == list(LETTERS)
    assert parse_shape_list("x..z") == ["X", "Y", "Z"]
    assert parse_shape_list("img/a.png,R") == ["img/a.png", "R"]
    with pytest.raises(ShapeError, match="empty letter range"):
        parse_shape_list("C..A")
    with pytest.raises(ShapeError, match="no shape"):
        parse_shape_list(" , ")


def test_otsu_threshold_two_spikes():
    gray = np.array([50] * 500 + [200] * 500, dtype=np.uint8)
    # every t in [50, 199] separates the classes equally well; the first maximum is 50
    t = otsu_threshold(gray)
    assert t == 50
    assert ((gray <= t) == (gray == 50)).all()


def test_otsu_threshold_bimodal_clusters():
    rng = np.random.default_rng(0)
    dark = rng.integers(20, 71, size=3000)
    light = rng.integers(170, 231, size=1000)
    gray = np.concatenate([dark, light]).astype(np.uint8)
    t = otsu_threshold(gray)
    assert 70 <= t < 170
    assert ((gray <= t) == (gray <= 70)).all()


def test_16bit_black_on_white_png(tmp_png):
    a = np.full((200, 200), 65535, dtype=np.uint16)
    a[50:150, 50:150] = 0
    assert get_shape(str(tmp_png(Image.fromarray(a), "bw16.png"))).n_cell == 484


def test_16bit_grey_levels_png(tmp_png):
    a = np.full((200, 200), 60000, dtype=np.uint16)  # light grey background (92 %)
    a[50:150, 50:150] = 10000  # dark grey square (15 %)
    assert get_shape(str(tmp_png(Image.fromarray(a), "grey16.png"))).n_cell == 484
