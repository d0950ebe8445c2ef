"""Drawing primitives shared by the prints of the synthetic objects (uint8 RGB images).

Features are bold (several texels of the minified image wide) because a die face covers only
~30 px at the default view; fine detail would alias instead of giving SIFT stable keypoints.
The patterns draw in place on a square or rectangular image, about its centre.
"""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

AA = cv2.LINE_AA
FONT = cv2.FONT_HERSHEY_DUPLEX
BOLD = cv2.FONT_HERSHEY_TRIPLEX
FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
         cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_SCRIPT_COMPLEX)

Colour = tuple[int, int, int]


def hsv(h: float, s: float, v: float) -> Colour:
    """8-bit RGB of hue ``h`` (turns, wrapped), saturation and value in [0, 1]."""
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, s, v)
    return int(r * 255), int(g * 255), int(b * 255)


def contrast(c: Colour) -> Colour:
    """Black or white, whichever stands out against ``c``."""
    luma = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
    return (15, 15, 15) if luma > 128 else (245, 245, 245)


def centered_text(img: np.ndarray, text: str, centre: tuple[float, float], scale: float,
                  colour: Colour, thickness: int, outline: Colour | None, font: int = BOLD) -> tuple[int, int]:
    """Draw ``text`` centred on ``centre`` (x, y); returns its (width, height) in pixels."""
    (w, h), _ = cv2.getTextSize(text, font, scale, thickness)
    org = (int(round(centre[0] - w / 2)), int(round(centre[1] + h / 2)))
    if outline is not None:
        cv2.putText(img, text, org, font, scale, outline, thickness + 6, AA)
    cv2.putText(img, text, org, font, scale, colour, thickness, AA)
    return w, h


def fitted_text(img: np.ndarray, text: str, centre: tuple[float, float], box: tuple[float, float],
                colour: Colour, font: int, outline: Colour | None = None) -> tuple[int, int]:
    """Draw ``text`` centred on ``centre`` as large as fits ``box`` (width, height) px."""
    probe = 10.0
    (w, h), _ = cv2.getTextSize(text, font, probe, 1)
    scale = probe * min(box[0] / w, box[1] / h)
    thickness = max(1, int(round(scale * 2.2)))
    return centered_text(img, text, centre, scale, colour, thickness, outline, font)


def barcode(img: np.ndarray, x0: int, y0: int, w: int, h: int, rng: np.random.Generator) -> None:
    """Random black bars in the box (x0, y0, w, h)."""
    x = x0
    while x < x0 + w:
        bar = int(rng.integers(2, 9))
        if rng.uniform() < 0.55:
            cv2.rectangle(img, (x, y0), (min(x + bar, x0 + w), y0 + h), (10, 10, 10), -1)
        x += bar


def _rotated_coords(shape: tuple[int, ...], rot: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates about the image centre, rotated by ``rot`` radians."""
    h, w = shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = w / 2.0, h / 2.0
    a = (xx - cx) * np.cos(rot) + (yy - cy) * np.sin(rot)
    b = -(xx - cx) * np.sin(rot) + (yy - cy) * np.cos(rot)
    return a, b


def checker(img: np.ndarray, ink: Colour, cell: float, rot: float) -> None:
    """A checkerboard of ``cell`` px squares turned by ``rot`` radians."""
    a, b = _rotated_coords(img.shape, rot)
    board = ((np.floor(a / cell) + np.floor(b / cell)) % 2).astype(bool)
    img[board] = ink


def stripes(img: np.ndarray, ink: Colour, period: float, rot: float, duty: float) -> None:
    """Parallel stripes across the direction ``rot`` radians, ``duty`` of each period inked."""
    a, _ = _rotated_coords(img.shape, rot)
    img[(a % period) < period * duty] = ink


def rings(img: np.ndarray, ink: Colour, period: float, duty: float) -> None:
    """Concentric rings about the centre."""
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - w / 2.0, yy - h / 2.0)
    img[(r % period) < period * duty] = ink


def waves(img: np.ndarray, ink: Colour, period: float, rot: float, amplitude: float) -> None:
    """Sine-shaped bands: a stripe pattern whose edges wave with ``amplitude`` px."""
    a, b = _rotated_coords(img.shape, rot)
    img[((a + amplitude * np.sin(2 * np.pi * b / period)) % period) < period * 0.45] = ink


def spot_grid(img: np.ndarray, ink: Colour, step: int) -> None:
    """A grid of alternating discs and squares, ``step`` px apart."""
    size = img.shape[0]
    for y in range(step // 2, size, step):
        for x in range(step // 2, size, step):
            if (x // step + y // step) % 2:
                cv2.circle(img, (x, y), int(step * 0.3), ink, -1, AA)
            else:
                h = int(step * 0.28)
                cv2.rectangle(img, (x - h, y - h), (x + h, y + h), ink, -1, AA)


def triangle_grid(img: np.ndarray, ink: Colour, step: int, rng: np.random.Generator) -> None:
    """Rows of triangles, each pointing a random way (corner-rich, no repeated orientation)."""
    h, w = img.shape[:2]
    for y in range(step // 2, h, step):
        for x in range(step // 2 + (y // step % 2) * step // 2, w, step):
            a = rng.uniform(0, 2 * np.pi) + np.arange(3) * 2 * np.pi / 3
            r = step * 0.38
            pts = np.c_[x + r * np.cos(a), y + r * np.sin(a)].astype(np.int32)
            cv2.fillPoly(img, [pts], ink, AA)


def random_polygons(img: np.ndarray, rng: np.random.Generator, count: int, radius: tuple[float, float]) -> None:
    """``count`` random 3-5 sided polygons in saturated colours in the middle half of a
    square image, outlined in black or white: corners that differ from tile to tile."""
    size = img.shape[0]
    s = size / 256.0
    for _ in range(count):
        n = int(rng.integers(3, 6))
        ctr = rng.uniform(0.25, 0.75, 2) * size
        rad = rng.uniform(*radius) * s
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        pts = np.c_[ctr[0] + rad * np.cos(ang), ctr[1] + rad * np.sin(ang)].astype(np.int32)
        col = hsv(rng.uniform(), 1.0, rng.choice([0.35, 1.0]))
        cv2.fillPoly(img, [pts], col, AA)
        cv2.polylines(img, [pts], True, contrast(col), max(1, int(3 * s)), AA)
