"""Procedural, sharp-featured textures for the synthetic objects (uint8 RGB arrays).

The textures are part of an object's identity, not of a scene: they are drawn from fixed
internal seeds, so every scene of the same object shows the same die or package. Features
are bold (several texels of the minified image wide) because a die face covers only ~30 px at
the default view; fine detail would alias instead of giving SIFT stable keypoints.
"""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

_AA = cv2.LINE_AA
_FONT = cv2.FONT_HERSHEY_DUPLEX
_BOLD = cv2.FONT_HERSHEY_TRIPLEX


def _rgb(h: float, s: float, v: float) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, s, v)
    return int(r * 255), int(g * 255), int(b * 255)


def _contrast(c: tuple[int, int, int]) -> tuple[int, int, int]:
    """Black or white, whichever stands out against ``c``."""
    luma = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
    return (15, 15, 15) if luma > 128 else (245, 245, 245)


def _centered_text(img: np.ndarray, text: str, centre: tuple[float, float], scale: float,
                   colour: tuple[int, int, int], thickness: int, outline: tuple[int, int, int] | None,
                   font: int = _BOLD) -> tuple[int, int]:
    (w, h), _ = cv2.getTextSize(text, font, scale, thickness)
    org = (int(round(centre[0] - w / 2)), int(round(centre[1] + h / 2)))
    if outline is not None:
        cv2.putText(img, text, org, font, scale, outline, thickness + 6, _AA)
    cv2.putText(img, text, org, font, scale, colour, thickness, _AA)
    return w, h


def die_face_tile(k: int, size: int = 256) -> np.ndarray:
    """Texture of die face ``k`` (0..11): (size, size, 3) uint8 RGB.

    Each face has its own background hue, one of four pattern families at its own frequency
    and angle, a few random polygons and the numeral k+1 (6 and 9 underlined), so that every
    face is distinguishable and corner-rich.
    """
    rng = np.random.default_rng(1000 + k)
    bg = _rgb(k / 12.0 + 0.02, 0.75, 0.95 if k % 2 == 0 else 0.6)
    ink = _contrast(bg)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = bg
    c = size / 2.0
    kind = k % 4
    s = size / 256.0
    if kind == 0:  # checkerboard, cell size per face
        cell = int((28 + 6 * (k // 4)) * s)
        yy, xx = np.mgrid[0:size, 0:size]
        rot = np.deg2rad(15 * k)
        a = (xx - c) * np.cos(rot) + (yy - c) * np.sin(rot)
        b = -(xx - c) * np.sin(rot) + (yy - c) * np.cos(rot)
        board = ((np.floor(a / cell) + np.floor(b / cell)) % 2).astype(bool)
        img[board] = ink
    elif kind == 1:  # bold stripes at a face-specific angle
        period = (40 + 8 * (k // 4)) * s
        yy, xx = np.mgrid[0:size, 0:size]
        rot = np.deg2rad(25 * k + 10)
        a = (xx - c) * np.cos(rot) + (yy - c) * np.sin(rot)
        img[(a % period) < period * 0.4] = ink
    elif kind == 2:  # concentric rings
        yy, xx = np.mgrid[0:size, 0:size]
        r = np.hypot(xx - c, yy - c)
        period = (30 + 6 * (k // 4)) * s
        img[(r % period) < period * 0.45] = ink
    else:  # grid of squares and discs
        step = int((52 + 8 * (k // 4)) * s)
        for y in range(step // 2, size, step):
            for x in range(step // 2, size, step):
                if (x // step + y // step) % 2:
                    cv2.circle(img, (x, y), int(step * 0.3), ink, -1, _AA)
                else:
                    h = int(step * 0.28)
                    cv2.rectangle(img, (x - h, y - h), (x + h, y + h), ink, -1, _AA)
    for _ in range(4):  # random polygons in saturated colours: distinct corners per face
        n = int(rng.integers(3, 6))
        ctr = rng.uniform(0.25, 0.75, 2) * size
        rad = rng.uniform(18, 34) * s
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        pts = np.c_[ctr[0] + rad * np.cos(ang), ctr[1] + rad * np.sin(ang)].astype(np.int32)
        col = _rgb(rng.uniform(), 1.0, rng.choice([0.35, 1.0]))
        cv2.fillPoly(img, [pts], col, _AA)
        cv2.polylines(img, [pts], True, _contrast(col), max(1, int(3 * s)), _AA)
    # The numeral: a white or black plate behind it keeps it legible on every pattern.
    num = str(k + 1)
    plate = _contrast(ink)
    cv2.circle(img, (int(c), int(c)), int(52 * s), plate, -1, _AA)
    cv2.circle(img, (int(c), int(c)), int(52 * s), ink, int(6 * s), _AA)
    w, h = _centered_text(img, num, (c, c), 2.2 * s if len(num) == 1 else 1.7 * s, ink,
                          int(7 * s), None)
    if num in ("6", "9"):
        y = int(c + h / 2 + 10 * s)
        cv2.line(img, (int(c - w / 2), y), (int(c + w / 2), y), ink, int(6 * s), _AA)
    return img


def _barcode(img: np.ndarray, x0: int, y0: int, w: int, h: int, rng: np.random.Generator) -> None:
    x = x0
    while x < x0 + w:
        bar = int(rng.integers(2, 9))
        if rng.uniform() < 0.55:
            cv2.rectangle(img, (x, y0), (min(x + bar, x0 + w), y0 + h), (10, 10, 10), -1)
        x += bar


def package_atlas(layout: dict[str, tuple[int, int, int, int]], shape: tuple[int, int]) -> np.ndarray:
    """Print of the candy package: (H, W, 3) uint8 RGB atlas.

    ``layout`` maps face names ('front', 'back', 'left', 'right', 'top', 'bottom') to texel
    rectangles (col0, row0, width, height); each rectangle is drawn upright as seen from
    outside the box. Front and back differ completely (brand art vs. barcode and text).
    """
    rng = np.random.default_rng(77)
    img = np.full((shape[0], shape[1], 3), 235, np.uint8)

    x, y, w, h = layout["front"]
    f = img[y:y + h, x:x + w]
    f[:] = (200, 30, 45)
    cv2.rectangle(f, (0, int(h * 0.62)), (w, int(h * 0.80)), (250, 200, 20), -1)
    for i in range(7):  # sun-burst logo
        ang = np.deg2rad(i * 360 / 7 + 10)
        p = np.array([[0.2 * w, 0.32 * h], [0.2 * w + 0.17 * w * np.cos(ang), 0.32 * h + 0.17 * w * np.sin(ang)],
                      [0.2 * w + 0.17 * w * np.cos(ang + 0.35), 0.32 * h + 0.17 * w * np.sin(ang + 0.35)]])
        cv2.fillPoly(f, [p.astype(np.int32)], (255, 230, 60), _AA)
    cv2.circle(f, (int(0.2 * w), int(0.32 * h)), int(0.08 * w), (30, 90, 200), -1, _AA)
    _centered_text(f, "MOOMIN", (0.64 * w, 0.26 * h), w / 330.0, (255, 255, 255), max(2, w // 60),
                   (40, 10, 10))
    _centered_text(f, "CANDY", (0.64 * w, 0.48 * h), w / 480.0, (250, 200, 20), max(2, w // 90),
                   (40, 10, 10))
    _centered_text(f, "FRUIT  MIX  40g", (0.5 * w, 0.71 * h), w / 640.0, (30, 20, 20), max(1, w // 150),
                   None, _FONT)
    for i in range(9):  # candy dots along the bottom
        col = _rgb(i / 9.0, 0.9, 1.0)
        cv2.circle(f, (int((i + 0.5) * w / 9), int(0.9 * h)), int(h * 0.06), col, -1, _AA)
        cv2.circle(f, (int((i + 0.5) * w / 9), int(0.9 * h)), int(h * 0.06), (20, 20, 20), 2, _AA)

    x, y, w, h = layout["back"]
    b = img[y:y + h, x:x + w]
    b[:] = (245, 240, 225)
    cv2.rectangle(b, (0, 0), (w, int(0.18 * h)), (30, 90, 200), -1)
    _centered_text(b, "INGREDIENTS", (0.5 * w, 0.09 * h), w / 700.0, (255, 255, 255), max(1, w // 160), None,
                   _FONT)
    for i in range(5):  # lines of "text": dark blocks of random length
        yy = int((0.27 + 0.09 * i) * h)
        xx = int(0.05 * w)
        while xx < 0.58 * w:
            ln = int(rng.integers(w // 40, w // 12))
            cv2.rectangle(b, (xx, yy), (min(xx + ln, int(0.58 * w)), yy + max(3, h // 40)), (40, 40, 40), -1)
            xx += ln + w // 60
    for i in range(5):  # nutrition table
        yy = int((0.25 + 0.1 * i) * h)
        cv2.rectangle(b, (int(0.63 * w), yy), (int(0.95 * w), yy + int(0.1 * h)), (20, 20, 20), max(1, w // 200))
        cv2.line(b, (int(0.8 * w), yy), (int(0.8 * w), yy + int(0.1 * h)), (20, 20, 20), max(1, w // 200))
    _barcode(b, int(0.06 * w), int(0.76 * h), int(0.45 * w), int(0.18 * h), rng)
    cv2.rectangle(b, (int(0.63 * w), int(0.8 * h)), (int(0.95 * w), int(0.95 * h)), (200, 30, 45), -1)

    sides = {"left": (250, 200, 20), "right": (30, 90, 200), "top": (200, 30, 45), "bottom": (60, 160, 60)}
    for name, col in sides.items():
        x, y, w, h = layout[name]
        s = img[y:y + h, x:x + w]
        s[:] = col
        _centered_text(s, name.upper(), (0.5 * w, 0.5 * h), h / 70.0, _contrast(col), max(1, h // 30), None,
                       _FONT)
        for i in range(0, w, max(8, h // 2)):
            cv2.rectangle(s, (i, 0), (i + max(3, h // 8), max(3, h // 8)), _contrast(col), -1)
    return img
