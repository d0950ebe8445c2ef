"""The prints of the candy package: print 0 is the original design, every other print number
draws its own (palette, brand and product names, logo shape, band, barcode placement).

Every print covers all six sides, front and back differ completely (brand art vs. barcode
and text), and no side is symmetric under a half turn. ``layout`` maps face names ('front',
'back', 'left', 'right', 'top', 'bottom') to texel rectangles (col0, row0, width, height);
each rectangle is drawn upright as seen from outside the box.
"""

from __future__ import annotations

import cv2
import numpy as np

from moomins.synth import textures as tx

Layout = dict[str, tuple[int, int, int, int]]

_SYLLABLES = ("MO", "MI", "KA", "LU", "ZO", "RA", "PI", "TO", "BE", "NU", "SU", "FA", "VO", "YU", "DA")
_PRODUCTS = ("CANDY", "MINTS", "DROPS", "CHEWS", "TOFFEE", "GUMMIES", "JELLIES")
_FLAVOURS = ("FRUIT MIX", "CHERRY", "LEMON", "MINT", "COLA", "BERRY", "ORANGE")
_LOGOS = ("sunburst", "star", "rings", "diamond", "flower")


def package_atlas(layout: Layout, shape: tuple[int, int], print_id: int = 0) -> np.ndarray:
    """Print ``print_id`` of the candy package: (H, W, 3) uint8 RGB atlas of ``shape``."""
    img = np.full((shape[0], shape[1], 3), 235, np.uint8)
    if print_id == 0:
        rng = np.random.default_rng(77)
        _original_front(_face(img, layout, "front"))
        _original_back(_face(img, layout, "back"), rng)
        _original_sides(img, layout)
        return img
    rng = np.random.default_rng([print_id, 77])
    hue = float(rng.uniform())
    palette = [tx.hsv(hue + dh, float(rng.uniform(0.7, 0.95)), float(rng.uniform(0.55, 0.95)))
               for dh in (0.0, float(rng.uniform(0.3, 0.7)), float(rng.uniform(0.1, 0.25)))]
    brand = "".join(rng.choice(_SYLLABLES, int(rng.integers(2, 4))))
    product = str(rng.choice(_PRODUCTS))
    _designed_front(_face(img, layout, "front"), palette, brand, product, rng)
    _designed_back(_face(img, layout, "back"), palette, rng)
    _designed_sides(img, layout, palette, (brand, product), rng)
    return img


def _face(img: np.ndarray, layout: Layout, name: str) -> np.ndarray:
    x, y, w, h = layout[name]
    return img[y:y + h, x:x + w]


def _original_front(f: np.ndarray) -> None:
    h, w = f.shape[:2]
    f[:] = (200, 30, 45)
    cv2.rectangle(f, (0, int(h * 0.62)), (w, int(h * 0.80)), (250, 200, 20), -1)
    for i in range(7):  # sun-burst logo
        ang = np.deg2rad(i * 360 / 7 + 10)
        p = np.array([[0.2 * w, 0.32 * h], [0.2 * w + 0.17 * w * np.cos(ang), 0.32 * h + 0.17 * w * np.sin(ang)],
                      [0.2 * w + 0.17 * w * np.cos(ang + 0.35), 0.32 * h + 0.17 * w * np.sin(ang + 0.35)]])
        cv2.fillPoly(f, [p.astype(np.int32)], (255, 230, 60), tx.AA)
    cv2.circle(f, (int(0.2 * w), int(0.32 * h)), int(0.08 * w), (30, 90, 200), -1, tx.AA)
    tx.centered_text(f, "MOOMIN", (0.64 * w, 0.26 * h), w / 330.0, (255, 255, 255), max(2, w // 60),
                     (40, 10, 10))
    tx.centered_text(f, "CANDY", (0.64 * w, 0.48 * h), w / 480.0, (250, 200, 20), max(2, w // 90),
                     (40, 10, 10))
    tx.centered_text(f, "FRUIT  MIX  40g", (0.5 * w, 0.71 * h), w / 640.0, (30, 20, 20), max(1, w // 150),
                     None, tx.FONT)
    for i in range(9):  # candy dots along the bottom
        col = tx.hsv(i / 9.0, 0.9, 1.0)
        cv2.circle(f, (int((i + 0.5) * w / 9), int(0.9 * h)), int(h * 0.06), col, -1, tx.AA)
        cv2.circle(f, (int((i + 0.5) * w / 9), int(0.9 * h)), int(h * 0.06), (20, 20, 20), 2, tx.AA)


def _text_lines(b: np.ndarray, x0: float, x1: float, y0: float, lines: int, rng: np.random.Generator) -> None:
    """Lines of "text": dark blocks of random length between x0 and x1 (fractions of the width)."""
    h, w = b.shape[:2]
    for i in range(lines):
        yy = int((y0 + 0.09 * i) * h)
        xx = int(x0 * w)
        while xx < x1 * w:
            ln = int(rng.integers(w // 40, w // 12))
            cv2.rectangle(b, (xx, yy), (min(xx + ln, int(x1 * w)), yy + max(3, h // 40)), (40, 40, 40), -1)
            xx += ln + w // 60


def _nutrition_table(b: np.ndarray, x0: float, x1: float, divider: float, y0: float) -> None:
    """Five rows of two cells between x0 and x1, split at ``divider`` (fractions of the width)."""
    h, w = b.shape[:2]
    line = max(1, w // 200)
    for i in range(5):
        yy = int((y0 + 0.1 * i) * h)
        cv2.rectangle(b, (int(x0 * w), yy), (int(x1 * w), yy + int(0.1 * h)), (20, 20, 20), line)
        cv2.line(b, (int(divider * w), yy), (int(divider * w), yy + int(0.1 * h)), (20, 20, 20), line)


def _original_back(b: np.ndarray, rng: np.random.Generator) -> None:
    h, w = b.shape[:2]
    b[:] = (245, 240, 225)
    cv2.rectangle(b, (0, 0), (w, int(0.18 * h)), (30, 90, 200), -1)
    tx.centered_text(b, "INGREDIENTS", (0.5 * w, 0.09 * h), w / 700.0, (255, 255, 255), max(1, w // 160), None,
                     tx.FONT)
    _text_lines(b, 0.05, 0.58, 0.27, 5, rng)
    _nutrition_table(b, 0.63, 0.95, 0.8, 0.25)
    tx.barcode(b, int(0.06 * w), int(0.76 * h), int(0.45 * w), int(0.18 * h), rng)
    cv2.rectangle(b, (int(0.63 * w), int(0.8 * h)), (int(0.95 * w), int(0.95 * h)), (200, 30, 45), -1)


def _original_sides(img: np.ndarray, layout: Layout) -> None:
    sides = {"left": (250, 200, 20), "right": (30, 90, 200), "top": (200, 30, 45), "bottom": (60, 160, 60)}
    for name, col in sides.items():
        s = _face(img, layout, name)
        h, w = s.shape[:2]
        s[:] = col
        tx.centered_text(s, name.upper(), (0.5 * w, 0.5 * h), h / 70.0, tx.contrast(col), max(1, h // 30), None,
                         tx.FONT)
        for i in range(0, w, max(8, h // 2)):
            cv2.rectangle(s, (i, 0), (i + max(3, h // 8), max(3, h // 8)), tx.contrast(col), -1)


def _logo(f: np.ndarray, kind: str, centre: tuple[float, float], r: float, colours: list[tx.Colour],
          rng: np.random.Generator) -> None:
    """One logo of radius ``r`` px; its spokes start at a random angle (no half-turn symmetry)."""
    cx, cy = centre
    a0 = float(rng.uniform(0, 2 * np.pi))
    if kind in ("sunburst", "flower"):
        n = int(rng.integers(5, 10))
        for i in range(n):
            a = a0 + 2 * np.pi * i / n
            if kind == "sunburst":
                p = np.array([[cx, cy], [cx + r * np.cos(a), cy + r * np.sin(a)],
                              [cx + r * np.cos(a + 0.35), cy + r * np.sin(a + 0.35)]])
                cv2.fillPoly(f, [p.astype(np.int32)], colours[1], tx.AA)
            else:
                cv2.circle(f, (int(cx + 0.6 * r * np.cos(a)), int(cy + 0.6 * r * np.sin(a))), int(0.35 * r),
                           colours[1], -1, tx.AA)
        cv2.circle(f, (int(cx), int(cy)), int(0.45 * r), colours[2], -1, tx.AA)
    elif kind == "star":
        n = int(rng.integers(5, 9))
        a = a0 + np.arange(2 * n) * np.pi / n
        rad = np.where(np.arange(2 * n) % 2 == 0, r, 0.45 * r)
        pts = np.c_[cx + rad * np.cos(a), cy + rad * np.sin(a)].astype(np.int32)
        cv2.fillPoly(f, [pts], colours[1], tx.AA)
        cv2.polylines(f, [pts], True, tx.contrast(colours[1]), max(1, int(r / 20)), tx.AA)
    elif kind == "rings":
        for i, frac in enumerate((1.0, 0.72, 0.44)):
            cv2.circle(f, (int(cx), int(cy)), int(frac * r), colours[1 + i % 2], -1, tx.AA)
        cv2.circle(f, (int(cx + 0.55 * r * np.cos(a0)), int(cy + 0.55 * r * np.sin(a0))), int(0.18 * r),
                   tx.contrast(colours[1]), -1, tx.AA)
    else:  # diamond with an off-centre notch
        pts = np.c_[cx + r * np.cos(np.arange(4) * np.pi / 2), cy + 0.8 * r * np.sin(np.arange(4) * np.pi / 2)]
        cv2.fillPoly(f, [pts.astype(np.int32)], colours[1], tx.AA)
        cv2.circle(f, (int(cx + 0.4 * r * np.cos(a0)), int(cy + 0.3 * r * np.sin(a0))), int(0.22 * r),
                   colours[2], -1, tx.AA)


def _designed_front(f: np.ndarray, palette: list[tx.Colour], brand: str, product: str,
                    rng: np.random.Generator) -> None:
    h, w = f.shape[:2]
    f[:] = palette[0]
    band_y = float(rng.uniform(0.55, 0.7))
    cv2.rectangle(f, (0, int(band_y * h)), (w, int((band_y + 0.17) * h)), palette[1], -1)
    logo_left = bool(rng.uniform() < 0.5)
    lx, tx0 = (0.2, 0.63) if logo_left else (0.8, 0.37)
    _logo(f, str(rng.choice(_LOGOS)), (lx * w, 0.32 * h), 0.16 * w, palette, rng)
    dark = tx.contrast(palette[1])
    font = int(rng.choice(tx.FONTS[:4]))
    tx.fitted_text(f, brand, (tx0 * w, 0.22 * h), (0.5 * w, 0.2 * h), tx.contrast(palette[0]), font, dark)
    tx.fitted_text(f, product, (tx0 * w, 0.44 * h), (0.42 * w, 0.14 * h), palette[1], font,
                   tx.contrast(palette[1]))
    label = f"{rng.choice(_FLAVOURS)}  {int(rng.integers(3, 13)) * 10}g"
    tx.fitted_text(f, label, (0.5 * w, (band_y + 0.085) * h), (0.8 * w, 0.1 * h), dark, tx.FONT)
    dots_y = 0.9 if band_y < 0.63 else 0.08  # a row of candy dots off the band, top or bottom
    n = int(rng.integers(6, 11))
    hue0 = float(rng.uniform())
    for i in range(n):
        centre = (int((i + 0.5) * w / n), int(dots_y * h))
        cv2.circle(f, centre, int(h * 0.055), tx.hsv(hue0 + i / n, 0.9, 1.0), -1, tx.AA)
        cv2.circle(f, centre, int(h * 0.055), (20, 20, 20), 2, tx.AA)


def _designed_back(b: np.ndarray, palette: list[tx.Colour], rng: np.random.Generator) -> None:
    h, w = b.shape[:2]
    b[:] = (245, 240, 225) if rng.uniform() < 0.6 else (225, 235, 245)
    header_top = bool(rng.uniform() < 0.5)
    y0, y1 = (0.0, 0.18) if header_top else (0.82, 1.0)
    cv2.rectangle(b, (0, int(y0 * h)), (w, int(y1 * h)), palette[0], -1)
    tx.fitted_text(b, "INGREDIENTS", (0.5 * w, (y0 + y1) / 2 * h), (0.5 * w, 0.1 * h), tx.contrast(palette[0]),
                   tx.FONT)
    body = 0.25 if header_top else 0.06
    table_right = bool(rng.uniform() < 0.5)
    text_x, table_x = ((0.05, 0.58), (0.63, 0.95, 0.8)) if table_right else ((0.42, 0.95), (0.05, 0.37, 0.22))
    _text_lines(b, *text_x, body + 0.02, 4, rng)
    _nutrition_table(b, *table_x, body)
    # The barcode goes to one of the free corners below the text, the colour block beside it.
    bar_left = bool(rng.uniform() < 0.5)
    by = (body + 0.52) * h  # below the five rows of the table
    bx = (0.06 if bar_left else 0.5) * w
    tx.barcode(b, int(bx), int(by), int(0.42 * w), int(0.16 * h), rng)
    cx = (0.63 if bar_left else 0.06) * w
    cv2.rectangle(b, (int(cx), int(by)), (int(cx + 0.3 * w), int(by + 0.14 * h)), palette[1], -1)


def _designed_sides(img: np.ndarray, layout: Layout, palette: list[tx.Colour], words: tuple[str, str],
                    rng: np.random.Generator) -> None:
    colours = [palette[int(i) % 3] for i in rng.permutation(4)]
    for k, name in enumerate(("left", "right", "top", "bottom")):
        s = _face(img, layout, name)
        h, w = s.shape[:2]
        col = colours[k]
        s[:] = col
        ink = tx.contrast(col)
        text = f"{words[k % 2]} {name.upper()}"
        tx.fitted_text(s, text, (0.45 * w, 0.55 * h), (0.7 * w, 0.5 * h), ink, tx.FONT)
        mark = max(3, h // 8)
        edge_top = bool(rng.uniform() < 0.5)  # ticks along one long edge only
        y = 0 if edge_top else h - mark
        for i in range(0, w, max(8, h // 2)):
            cv2.rectangle(s, (i, y), (i + mark, y + mark), ink, -1)
