"""The prints of the die's twelve faces: print 0 is the original design, every other print
number draws its own style (palette, pattern families, symbols, font, plate and layout).

Whatever the print, every face differs from the others in background hue, pattern and symbol,
and carries off-centre polygons, so the print breaks all rotational symmetries of the
dodecahedron. A print is part of an object's identity: it depends on the print number only,
never on the scene's seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from moomins.synth import textures as tx

_SYMBOLS = {
    "arabic": [str(i) for i in range(1, 13)],
    "letters": list("ABCDEFGHJKLM"),
    "roman": ["I", "II", "III", "IV", "V", "VI", "VII", "VIII", "IX", "X", "XI", "XII"],
}
# Symbols that read as another symbol of the set when the face is turned upside down.
_UNDERLINED = {"6", "9", "IX", "XI"}
_PATTERNS = ("checker", "stripes", "rings", "spots", "triangles", "waves")
# Plate shapes: a disc or a regular polygon (corners, first corner angle).
_PLATES = {"circle": (0, 0.0), "square": (4, np.pi / 4), "diamond": (4, 0.0), "hexagon": (6, 0.0)}


def die_face_tile(k: int, size: int = 256, print_id: int = 0) -> np.ndarray:
    """Texture of die face ``k`` (0..11) in print ``print_id``: (size, size, 3) uint8 RGB."""
    if print_id == 0:
        return _original_tile(k, size)
    return _styled_tile(k, size, _style(print_id), np.random.default_rng([print_id, 1000 + k]))


def _original_tile(k: int, size: int) -> np.ndarray:
    """Each face has its own background hue, one of four pattern families at its own frequency
    and angle, a few random polygons and the numeral k+1 (6 and 9 underlined)."""
    rng = np.random.default_rng(1000 + k)
    bg = tx.hsv(k / 12.0 + 0.02, 0.75, 0.95 if k % 2 == 0 else 0.6)
    ink = tx.contrast(bg)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = bg
    s = size / 256.0
    kind = k % 4
    if kind == 0:
        tx.checker(img, ink, int((28 + 6 * (k // 4)) * s), np.deg2rad(15 * k))
    elif kind == 1:
        tx.stripes(img, ink, (40 + 8 * (k // 4)) * s, np.deg2rad(25 * k + 10), 0.4)
    elif kind == 2:
        tx.rings(img, ink, (30 + 6 * (k // 4)) * s, 0.45)
    else:
        tx.spot_grid(img, ink, int((52 + 8 * (k // 4)) * s))
    tx.random_polygons(img, rng, 4, (18, 34))
    # The numeral: a white or black plate behind it keeps it legible on every pattern.
    c = size / 2.0
    num = str(k + 1)
    plate = tx.contrast(ink)
    cv2.circle(img, (int(c), int(c)), int(52 * s), plate, -1, tx.AA)
    cv2.circle(img, (int(c), int(c)), int(52 * s), ink, int(6 * s), tx.AA)
    w, h = tx.centered_text(img, num, (c, c), 2.2 * s if len(num) == 1 else 1.7 * s, ink, int(7 * s), None)
    if num in _UNDERLINED:
        y = int(c + h / 2 + 10 * s)
        cv2.line(img, (int(c - w / 2), y), (int(c + w / 2), y), ink, int(6 * s), tx.AA)
    return img


@dataclass(frozen=True)
class _Style:
    """What a print shares over its twelve faces."""

    hue0: float
    hue_order: tuple[int, ...]  # face k gets hue hue0 + hue_order[k] / 12: twelve distinct hues
    saturation: float
    values: tuple[float, float]  # background value of even / odd faces
    coloured_ink: bool  # pattern ink: a complementary colour, else black or white
    patterns: tuple[str, ...]
    symbols: str
    font: int
    plate: str
    plate_offset: tuple[float, float]  # plate centre from the tile centre, in tile widths
    plate_radius: float  # in tile widths
    polygons: int


def _style(print_id: int) -> _Style:
    rng = np.random.default_rng([print_id, 7])
    n_patterns = int(rng.integers(2, 5))
    return _Style(
        hue0=float(rng.uniform()),
        hue_order=tuple(int(i) for i in rng.permutation(12)),
        saturation=float(rng.uniform(0.45, 0.95)),
        values=(float(rng.uniform(0.8, 1.0)), float(rng.uniform(0.45, 0.7))),
        coloured_ink=bool(rng.uniform() < 0.5),
        patterns=tuple(str(p) for p in rng.choice(_PATTERNS, n_patterns, replace=False)),
        symbols=list(_SYMBOLS)[(print_id - 1) % len(_SYMBOLS)],  # consecutive prints differ in symbols
        font=int(rng.choice(tx.FONTS)),
        plate=str(rng.choice(list(_PLATES))),
        plate_offset=(float(rng.uniform(-0.08, 0.08)), float(rng.uniform(-0.08, 0.08))),
        plate_radius=float(rng.uniform(0.17, 0.23)),
        polygons=int(rng.integers(2, 7)),
    )


def _pattern(img: np.ndarray, name: str, ink: tx.Colour, s: float, rng: np.random.Generator) -> None:
    period = float(rng.uniform(26, 50)) * s
    rot = float(rng.uniform(0, np.pi))
    if name == "checker":
        tx.checker(img, ink, period, rot)
    elif name == "stripes":
        tx.stripes(img, ink, period, rot, float(rng.uniform(0.3, 0.5)))
    elif name == "rings":
        tx.rings(img, ink, period, float(rng.uniform(0.35, 0.55)))
    elif name == "spots":
        tx.spot_grid(img, ink, int(period * 1.5))
    elif name == "triangles":
        tx.triangle_grid(img, ink, int(period * 1.4), rng)
    else:
        tx.waves(img, ink, period * 1.3, rot, period * 0.3)


def _styled_tile(k: int, size: int, style: _Style, rng: np.random.Generator) -> np.ndarray:
    s = size / 256.0
    hue = style.hue0 + style.hue_order[k] / 12.0
    bg = tx.hsv(hue, style.saturation, style.values[k % 2])
    ink = tx.hsv(hue + 0.5, 0.9, 0.25 if k % 2 == 0 else 1.0) if style.coloured_ink else tx.contrast(bg)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = bg
    _pattern(img, style.patterns[k % len(style.patterns)], ink, s, rng)
    tx.random_polygons(img, rng, style.polygons, (16, 30))
    centre = (size * (0.5 + style.plate_offset[0]), size * (0.5 + style.plate_offset[1]))
    _symbol(img, _SYMBOLS[style.symbols][k], centre, style, s, ink)
    return img


def _symbol(img: np.ndarray, symbol: str, centre: tuple[float, float], style: _Style, s: float,
            ink: tx.Colour) -> None:
    """The face's symbol on a plate in black or white: legible over every pattern."""
    size = img.shape[0]
    r = style.plate_radius * size
    cx, cy = int(centre[0]), int(centre[1])
    plate = tx.contrast(ink)
    corners, a0 = _PLATES[style.plate]
    if corners == 0:
        cv2.circle(img, (cx, cy), int(r), plate, -1, tx.AA)
        cv2.circle(img, (cx, cy), int(r), ink, max(1, int(5 * s)), tx.AA)
    else:
        ang = a0 + np.arange(corners) * 2 * np.pi / corners
        pts = np.c_[cx + r * np.cos(ang), cy + r * np.sin(ang)].astype(np.int32)
        cv2.fillPoly(img, [pts], plate, tx.AA)
        cv2.polylines(img, [pts], True, ink, max(1, int(5 * s)), tx.AA)
    w, h = tx.fitted_text(img, symbol, centre, (1.4 * r, 1.05 * r), ink, style.font)
    if symbol in _UNDERLINED:
        y = int(centre[1] + h / 2 + 8 * s)
        cv2.line(img, (int(centre[0] - w / 2), y), (int(centre[0] + w / 2), y), ink, max(1, int(5 * s)), tx.AA)
