"""Draw the study's unseen shapes (never trained on): `python docs/shapes/draw.py` writes the PNGs here.

Dark = inside, as every shape image; lamarl scales each to the default 1.6 m^2 of cells.
"""

import math
from pathlib import Path

from PIL import Image, ImageDraw

SIZE = 600
HERE = Path(__file__).resolve().parent


def canvas():
    img = Image.new("L", (SIZE, SIZE), 255)
    return img, ImageDraw.Draw(img)


def star(points: int = 5, outer: float = 280, inner: float = 120):
    img, draw = canvas()
    c = SIZE / 2
    verts = []
    for k in range(2 * points):
        r = outer if k % 2 == 0 else inner
        a = math.pi / 2 + k * math.pi / points
        verts.append((c + r * math.cos(a), c - r * math.sin(a)))
    draw.polygon(verts, fill=0)
    return img


def ring(outer: float = 270, inner: float = 150):
    img, draw = canvas()
    c = SIZE / 2
    draw.ellipse([c - outer, c - outer, c + outer, c + outer], fill=0)
    draw.ellipse([c - inner, c - inner, c + inner, c + inner], fill=255)
    return img


def arrow():
    img, draw = canvas()
    draw.polygon([(40, 220), (330, 220), (330, 100), (560, 300), (330, 500), (330, 380), (40, 380)], fill=0)
    return img


def zigzag(width: float = 90):
    img, draw = canvas()
    pts = [(60, 120), (220, 480), (380, 120), (540, 480)]
    draw.line(pts, fill=0, width=int(width), joint="curve")
    return img


if __name__ == "__main__":
    for name, make in (("star", star), ("ring", ring), ("arrow", arrow), ("zigzag", zigzag)):
        make().save(HERE / f"{name}.png")
        print(f"wrote {HERE / name}.png")
