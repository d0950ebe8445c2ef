"""Offline instance segmentation without learned weights (``segmenter=classical``).

The scene of a bin-picking photo is a plain support (a tray, a belt, a floor) with many copies
of one object on it. The algorithm:

1. **Background model.** A smooth colour field (a quadratic polynomial in the pixel position,
   per Lab channel) fitted robustly: first to the image border, then iteratively to every pixel
   the current model calls background. Its residual covariance is estimated from the inliers
   (median absolute deviation, so objects in the fit do not inflate it).
2. **Foreground.** Pixels whose Mahalanobis distance to the background colour exceeds
   ``threshold``. A shadow (the support, darker, same chromaticity) is not foreground: a pixel
   darker than the background whose chromaticity distance is small is rejected unless it lies
   inside an object's filled region.
3. **Morphology.** Opening removes speckles of render or sensor noise, closing bridges thin
   gaps inside an object, small holes (a specular speck matching the support) are filled; large
   ones (the support seen through a nut or between parts) stay open for step 5.
4. **Boundary refinement.** Pixels on a silhouette mix object and support colours; their mixing
   fraction is estimated from the colour of the object just inside and of the background model,
   and a pixel belongs to the object when the object covers at least half of it. This matches
   the point-sampled masks of a renderer and the half-pixel a threshold would add outside.
5. **Instances.** Connected components, completed by the pixels inside their hull that differ
   from the support; a component much larger than the typical instance or far from convex
   (touching instances) is split by a watershed on the distance transform of its core, the
   over-split parts merged back and each part completed inside its own hull
   (:mod:`.split`, which also says how the typical size is found when most components are
   piles). Components much smaller than the typical instance are fragments: rejected and
   reported.

Sizes are relative to the typical instance (the instances are identical objects), so the same
settings work at any resolution. Everything here is numpy / OpenCV / scikit-image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import cv2
import numpy as np
from scipy import ndimage

from moomins.datamodules.readers.options import to_schema
from moomins.errors import ConfigError, SceneError
from moomins.init.colour import to_lab
from moomins.init.segmentation.split import (edge_split, edge_strength, fill_small_holes, merge_parts,
                                             solidity, typical_area, watershed_split)


@dataclass
class ClassicalOptions:
    """``segmenter=classical``: the settings of :func:`segment_classical` (its steps: the module docstring)."""

    name: str = "classical"
    threshold: float = 6.0  # robust sigmas from the support colour that make a pixel foreground
    # a pixel darker than the support whose RGB direction is within this many degrees of the
    # support's is shadow-like (0: no shadow handling) ...
    shadow_angle: float = 2.0
    shadow_darkest: float = 0.3  # ... unless it has less than this fraction of the support's brightness
    border: float = 0.02  # border strip seeding the background fit (fraction of min(H, W))
    poly_degree: int = 2  # background colour field: polynomial degree in (u, v) (0: one colour)
    open_px: float = 1.0  # opening radius, px at 640 px width (scaled)
    close_px: float = 2.0  # closing radius, px at 640 px width (scaled)
    refine_boundary: bool = False  # re-decide silhouette pixels by estimated coverage (step 4)
    split: bool = True  # watershed split of touching instances
    split_area: float = 1.6  # split components larger than this many typical areas ...
    split_solidity: float = 0.88  # ... or less convex than this (area / convex-hull area)
    min_area: float = 0.2  # fragments: smaller than this fraction of the typical area
    # components larger than this many typical areas after splitting are reported (kept: one
    # may be a group the watershed could not separate)
    max_area: float = 3.0
    min_pixels: int = 20  # absolute lower bound on an instance's area
    # holes up to this area (px at 640 px width, scaled by area) are specks of the object's own
    # colour and filled; larger ones are support seen through a part (a nut) or between parts
    # and kept, so that the distance transform can separate touching instances. 30 px: a die's
    # pips and specular spots fill, a nut's hole (about 200 px at 600 mm) does not
    max_hole: float = 30.0
    # split parts are merged back while their union is at most this many typical areas and as
    # convex as one instance (a ring or an elongated part splits into several maxima); 1.3:
    # above one instance's spread in area, below the two instances a true split separates
    merge_area: float = 1.3
    # a part still larger than split_area instances after the watershed (touching parts with no
    # narrowing between them) splits along its edges: pixels whose lightness gradient exceeds
    # this many support-noise sigmas per pixel (0: no edge split). 1.5: the creases between
    # metal parts; the support's own noise reaches 0.3-1.1 (95th percentile) on the dev scenes
    edge: float = 1.5
    # the edge strength's weight against the distance transform (in instance radii) in that
    # watershed; 1: an edge at the threshold weighs as much as one radius of distance
    edge_weight: float = 1.0

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None) -> "ClassicalOptions":
        """The options of the ``segmenter`` mapping ``cfg`` (unknown keys and bad ranges are errors)."""
        options = to_schema(cfg, cls, "segmenter")
        if options.threshold <= 0 or options.min_area < 0 or options.split_area <= 1:
            raise ConfigError("segmenter.threshold must be > 0, min_area >= 0 and split_area > 1")
        if min(options.max_hole, options.merge_area, options.edge, options.edge_weight) < 0:
            raise ConfigError("segmenter.max_hole, merge_area, edge and edge_weight must be >= 0 "
                              "(max_hole=inf fills every hole, merge_area=0 merges nothing, edge=0 "
                              "does not split along edges)")
        return options


@dataclass
class ClassicalResult:
    """Masks (J, H, W) bool in raster order of their centroids, and what happened."""

    masks: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------- colour
def _design(xs: np.ndarray, ys: np.ndarray, degree: int) -> np.ndarray:
    """Polynomial features of the normalised pixel coordinates, (N, terms)."""
    columns = [np.ones_like(xs)]
    for d in range(1, degree + 1):
        for i in range(d + 1):
            columns.append(xs ** (d - i) * ys ** i)
    return np.stack(columns, axis=1)


class BackgroundModel:
    """A smooth per-channel colour field with a robust residual scale.

    mean(u, v) is a polynomial in the pixel position; ``sigma`` (C,) the robust standard
    deviation of the residuals of the pixels it was fitted to.
    """

    def __init__(self, lab: np.ndarray, seed_mask: np.ndarray, degree: int, threshold: float,
                 iterations: int = 4, sample: int = 60000) -> None:
        H, W, C = lab.shape
        self.shape = (H, W)
        self.degree = degree
        yy, xx = np.mgrid[0:H, 0:W]
        self._x = (xx.ravel() / max(W - 1, 1) - 0.5).astype(np.float64)
        self._y = (yy.ravel() / max(H - 1, 1) - 0.5).astype(np.float64)
        values = lab.reshape(-1, C).astype(np.float64)
        rng = np.random.default_rng(0)
        inliers = seed_mask.ravel().copy()
        for _ in range(iterations):
            index = np.flatnonzero(inliers)
            if len(index) < 50:
                raise SceneError("the background could not be modelled: fewer than 50 pixels look like "
                                 "the support; use segmenter=files (masks from files) or segmenter=sam3")
            if len(index) > sample:
                index = rng.choice(index, sample, replace=False)
            A = _design(self._x[index], self._y[index], degree)
            self.coef, *_ = np.linalg.lstsq(A, values[index], rcond=None)
            residual = values[index] - A @ self.coef
            # MAD → sigma; a floor keeps a perfectly flat synthetic support from dividing by 0.
            self.sigma = np.maximum(1.4826 * np.median(np.abs(residual), axis=0), 0.25)
            inliers = self.distance(lab) < threshold

    def mean(self) -> np.ndarray:
        """(H, W, C) modelled background colour."""
        A = _design(self._x, self._y, self.degree)
        return (A @ self.coef).reshape(self.shape + (self.coef.shape[1],)).astype(np.float32)

    def residual(self, lab: np.ndarray) -> np.ndarray:
        """(H, W, C) residuals in robust sigmas."""
        return (lab - self.mean()) / self.sigma.astype(np.float32)

    def distance(self, lab: np.ndarray) -> np.ndarray:
        """(H·W,) Mahalanobis distance (diagonal, robust sigmas) of every pixel."""
        return np.sqrt((self.residual(lab) ** 2).sum(axis=2)).ravel()


def _shadow_like(image: np.ndarray, background_lab: np.ndarray, angle_deg: float,
                 darkest: float) -> np.ndarray:
    """(H, W) bool: the support seen through a shadow (a darker copy of its colour).

    Shading scales the support's RGB by a factor k < 1 and keeps its direction; grey and white
    parts of an object can look the same, so this only keeps such pixels from STARTING a
    region: inside an object they come back with the hole filling.
    """
    background = cv2.cvtColor(background_lab, cv2.COLOR_LAB2RGB).astype(np.float32)
    pixel = image.astype(np.float32)
    norm_p = np.linalg.norm(pixel, axis=2)
    norm_b = np.maximum(np.linalg.norm(background, axis=2), 1e-6)
    cos = (pixel * background).sum(axis=2) / np.maximum(norm_p * norm_b, 1e-6)
    k = norm_p / norm_b
    return (cos > np.cos(np.radians(angle_deg))) & (k < 1.0) & (k > darkest)


# ---------------------------------------------------------------------- morphology
def _disk(radius: float) -> np.ndarray:
    r = max(int(round(radius)), 0)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _clean(foreground: np.ndarray, open_r: float, close_r: float, max_hole: float) -> np.ndarray:
    mask = foreground.astype(np.uint8)
    if open_r >= 0.5:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(open_r))
    if close_r >= 0.5:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(close_r))
    return fill_small_holes(mask > 0, max_hole)


def _refine_boundary(mask: np.ndarray, lab: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Re-decide the pixels within one pixel of the silhouette by their coverage (step 4)."""
    inner = cv2.erode(mask.astype(np.uint8), _disk(1)) > 0
    core = cv2.erode(inner.astype(np.uint8), _disk(1)) > 0
    band = cv2.dilate(mask.astype(np.uint8), _disk(1)) > 0
    band &= ~core
    if not band.any() or not core.any():
        return mask
    # The object colour next to a boundary pixel: the nearest core pixel's colour.
    _, (iy, ix) = ndimage.distance_transform_edt(~core, return_indices=True)
    v, u = np.nonzero(band)
    obj = lab[iy[v, u], ix[v, u]]
    bg = background[v, u]
    pix = lab[v, u]
    direction = obj - bg
    norm2 = (direction ** 2).sum(axis=1)
    alpha = ((pix - bg) * direction).sum(axis=1) / np.maximum(norm2, 1e-6)
    refined = mask.copy()
    # A boundary pixel whose object and support colours are too close to tell keeps its label.
    decided = norm2 > 25.0
    refined[v[decided], u[decided]] = alpha[decided] >= 0.5
    return ndimage.binary_fill_holes(refined)


# ---------------------------------------------------------------------- instances
def _components(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """(count incl. background, labels, areas, centroids (x, y))."""
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return count, labels, stats[:, cv2.CC_STAT_AREA], centroids


def _box(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    H, W = mask.shape
    return (slice(max(ys.min() - pad, 0), min(ys.max() + pad + 1, H)),
            slice(max(xs.min() - pad, 0), min(xs.max() + pad + 1, W)))


def _hull(mask: np.ndarray) -> np.ndarray:
    """The filled convex hull of ``mask`` (pixel centres inside or on the hull)."""
    hull = cv2.convexHull(cv2.findNonZero(mask.astype(np.uint8)))
    out = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(out, hull, 1)
    return out > 0


def _largest(mask: np.ndarray) -> np.ndarray:
    count, labels, areas, _ = _components(mask)
    if count <= 2:
        return mask
    return labels == 1 + int(np.argmax(areas[1:]))


def _complete(core: np.ndarray, weak: np.ndarray, taken: np.ndarray, max_hole: float) -> np.ndarray:
    """An instance from its core: the core plus the pixels inside the core's convex hull that
    differ from the support (grey or shadowed parts of the object), then holes filled.

    Shadows outside the hull stay out; a non-convex object keeps its concavities wherever the
    support shows through them (those pixels do not differ from the support)."""
    return fill_small_holes(core | (weak & _hull(core) & ~taken), max_hole)


# A piece of an instance mask: the box of the image it lies in and its mask inside that box.
Piece = tuple[tuple[slice, slice], np.ndarray]


def _foreground(image: np.ndarray, options: ClassicalOptions, scale: float,
                ) -> tuple[np.ndarray, BackgroundModel, np.ndarray, np.ndarray, np.ndarray]:
    """Steps 1-3: (Lab image, background model, its mean colour, the pixels that differ from
    the support ("weak", shadows included), the cleaned cores that start instances)."""
    H, W = image.shape[:2]
    lab = to_lab(image)
    strip = max(2, int(round(options.border * min(H, W))))
    seed = np.zeros((H, W), bool)
    seed[:strip], seed[-strip:], seed[:, :strip], seed[:, -strip:] = True, True, True, True
    model = BackgroundModel(lab, seed, options.poly_degree, threshold=options.threshold)
    background = model.mean()
    distance = np.sqrt((model.residual(lab) ** 2).sum(axis=2))
    weak = distance > options.threshold
    strong = weak
    if image.shape[2] == 3 and options.shadow_angle > 0:
        strong = weak & ~_shadow_like(image, background, options.shadow_angle, options.shadow_darkest)
    cores = _clean(strong, options.open_px * scale, options.close_px * scale, options.max_hole * scale ** 2)
    return lab, model, background, weak, cores


def _pieces_from_cores(labels: np.ndarray, count: int, areas: np.ndarray, centroids: np.ndarray,
                       weak: np.ndarray, pad: int, max_hole: float, options: ClassicalOptions,
                       report: dict[str, Any]) -> list[Piece]:
    """Every core component large enough, completed by the weak pixels inside its hull (holes
    up to ``max_hole`` px filled); the too small ones reported as fragments."""
    pieces: list[Piece] = []
    for k in range(1, count):
        if areas[k] < options.min_pixels:
            report["fragments"].append({"area": int(areas[k]), "stage": "core",
                                        "centre": [float(v) for v in centroids[k]]})
            continue
        box = _box(labels == k, pad)
        core = labels[box] == k
        taken = (labels[box] > 0) & ~core
        pieces.append((box, _complete(core, weak[box], taken, max_hole)))
    return pieces


def _split_along_edges(parts: list[np.ndarray], strength: np.ndarray, typical: float,
                       options: ClassicalOptions) -> list[np.ndarray]:
    """The parts still larger than ``split_area`` instances (parts that touch without a
    narrowing, like a pile of metal parts) split again along their edges, then merged back."""
    radius = np.sqrt(typical / np.pi)
    out: list[np.ndarray] = []
    for part in parts:
        if part.sum() > options.split_area * typical:
            out.extend(merge_parts(edge_split(part, strength, radius, options.edge, options.edge_weight),
                                   typical, options.merge_area, options.split_solidity))
        else:
            out.append(part)
    return out


def _split_touching(pieces: list[Piece], cores: np.ndarray, weak: np.ndarray, strength: np.ndarray,
                    typical: float, options: ClassicalOptions, scale: float,
                    report: dict[str, Any]) -> list[Piece]:
    """Step 5's watershed: pieces much larger than ``typical`` or far from convex split."""
    radius = np.sqrt(typical / np.pi)
    max_hole = options.max_hole * scale ** 2
    result = []
    for box, piece in pieces:
        area = piece.sum()
        if area > options.split_area * typical or (
                area > 0.5 * typical and solidity(ndimage.binary_fill_holes(piece)) < options.split_solidity):
            core = fill_small_holes(piece & cores[box], max_hole)
            parts = merge_parts(watershed_split(core, radius), typical, options.merge_area,
                                options.split_solidity)
            if options.edge > 0:
                parts = _split_along_edges(parts, strength[box], typical, options)
            report["split"] += len(parts) - 1
            if len(parts) > 1:
                # Complete each part from its own core: the pair's hull spans the shadow
                # between the two instances, each part's hull does not.
                claimed = np.any(parts, axis=0)
                parts = [_complete(part, weak[box] & piece & ~claimed, np.zeros_like(part), max_hole)
                         for part in parts]
            else:
                parts = [piece]
            result.extend((box, part) for part in parts)
        else:
            result.append((box, piece))
    return result


def _instances(pieces: list[Piece], lab: np.ndarray, background: np.ndarray, typical: float,
               options: ClassicalOptions, report: dict[str, Any]) -> list[tuple[float, float, np.ndarray]]:
    """The full-frame masks of the pieces that are instances, as (centre y, centre x, mask);
    fragments and oversized pieces reported."""
    H, W = lab.shape[:2]
    kept = []
    occupied = np.zeros((H, W), bool)
    for box, piece in pieces:
        if options.refine_boundary:
            piece = _largest(_refine_boundary(piece, lab[box], background[box]))
        full = np.zeros((H, W), bool)
        full[box] = piece
        full &= ~occupied  # refinement may reach a neighbour's boundary pixel: first come keeps it
        occupied |= full
        area = int(full.sum())
        if area == 0:
            continue
        ys, xs = np.nonzero(full)
        centre = [float(xs.mean()), float(ys.mean())]
        if area < max(options.min_area * typical, options.min_pixels):
            report["fragments"].append({"area": area, "centre": centre, "stage": "instance"})
            continue
        if area > options.max_area * typical:
            report["oversized"].append({"area": area, "centre": centre})
        kept.append((centre[1], centre[0], full))
    return kept


def segment_classical(image: np.ndarray, options: ClassicalOptions | None = None) -> ClassicalResult:
    """Instance masks of the objects on a plain support in ``image`` (H, W, C) float32 [0, 1].

    Raises :class:`~moomins.errors.SceneError` when nothing or only fragments stand out.
    """
    options = options or ClassicalOptions()
    scale = image.shape[1] / 640.0
    lab, model, background, weak, cores = _foreground(image, options, scale)

    count, labels, areas, centroids = _components(cores)
    if count <= 1:
        raise SceneError("segmenter=classical found no object: nothing differs from the support "
                         f"by more than segmenter.threshold={options.threshold}; lower it or use "
                         "segmenter=files or segmenter=sam3")
    report: dict[str, Any] = {"name": "classical", "components": int(count - 1), "split": 0,
                              "fragments": [], "oversized": [],
                              "background_sigma": [float(v) for v in model.sigma]}
    max_hole = options.max_hole * scale ** 2
    pieces = _pieces_from_cores(labels, count, areas, centroids, weak, int(np.ceil(2 * scale)) + 2,
                                max_hole, options, report)
    # The cores with their large holes open: the support seen through and between parts.
    # Distance maxima under 4 px (at 640 px width) are rims and protrusions of a pile, not
    # an instance's fattest place (2 px: metal dev piles over-split into ~2x the fragments).
    open_cores = [fill_small_holes(m & cores[box], max_hole) for box, m in pieces]
    typical = typical_area([m for _, m in pieces], open_cores, options.split_solidity, 4 * scale)
    if options.split and pieces:
        strength = edge_strength(lab[..., 0], float(model.sigma[0]), scale)
        pieces = _split_touching(pieces, cores, weak, strength, typical, options, scale, report)
        typical = float(np.median([m.sum() for _, m in pieces]))

    kept = _instances(pieces, lab, background, typical, options, report)
    if not kept:
        raise SceneError("segmenter=classical found only fragments; lower segmenter.min_area or use "
                         "segmenter=files or segmenter=sam3")
    kept.sort(key=lambda item: (item[0], item[1]))
    masks = np.stack([piece for _, _, piece in kept])
    report["instances"] = len(masks)
    report["median_area"] = typical
    return ClassicalResult(masks=masks, report=report)
