"""Splitting touching instances for ``segmenter=classical`` (step 5 of :mod:`.classical`).

A pile of touching, occluding parts is one connected component whose area says nothing about
one instance's, so the typical instance size comes first:

1. **Typical size.** The median area of the convex-looking components when there are at least
   three (a separated instance of a compact object is close to convex, merged ones are not);
   otherwise the inscribed radii of the foreground: the heights of the distance transform's
   local maxima are the radii of the parts' fattest places, about one per visible part, however
   many of them touch. Holes are not filled before this (only specks): the support seen through
   a nut, or between two parts, is what separates them.
2. **Watershed.** A component to split is flooded on its negated distance transform from the
   distance maxima at least about one instance radius apart.
3. **Merge.** The watershed over-splits an elongated part (and a ring: a nut seen face-on has
   a maximum all around its hole); two touching parts are merged back while their union is no
   larger than ``merge_area`` instances and, holes filled, as convex as one instance.
4. **Edges.** Parts that touch without a narrowing between them (a pile of metal parts, whose
   holes are dark, not the support) stay several instances large. Such a part is cut along its
   edges (a high lightness gradient: the creases and shading steps between parts), seeded at
   the distance maxima of what is left, flooded on the edge strength and the distance, and
   merged back as in step 3.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage


def fill_small_holes(mask: np.ndarray, max_area: float) -> np.ndarray:
    """``mask`` with its holes of at most ``max_area`` pixels filled (inf: every hole)."""
    if not np.isfinite(max_area):
        return ndimage.binary_fill_holes(mask)
    holes = ndimage.binary_fill_holes(mask) & ~mask
    count, labels, stats, _ = cv2.connectedComponentsWithStats(holes.astype(np.uint8), connectivity=4)
    small = np.zeros(count, bool)
    small[1:] = stats[1:, cv2.CC_STAT_AREA] <= max_area
    return mask | small[labels]


def solidity(mask: np.ndarray) -> float:
    """Area over convex-hull area (both in pixel areas), 1 for a convex mask."""
    points = cv2.findNonZero(mask.astype(np.uint8))
    hull = cv2.convexHull(points)
    hull_area = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0  # pixel areas
    return float(mask.sum() / hull_area)


def typical_area(pieces: list[np.ndarray], cores: list[np.ndarray], min_solidity: float,
                 min_radius: float) -> float:
    """The area of one instance (step 1) from the components ``pieces`` (holes filled) and
    their ``cores`` (the same pixels, only small holes filled); ``min_radius`` (px) ignores
    the distance maxima of specks and thin rims."""
    from skimage.feature import peak_local_max

    areas = np.array([m.sum() for m in pieces], float)
    if not len(areas):
        return 1.0
    solid = np.array([solidity(ndimage.binary_fill_holes(m)) >= min_solidity for m in pieces])
    if solid.sum() >= 3:
        return _weighted_median(areas[solid], areas[solid])
    heights: list[float] = []
    for core in cores:
        dist = ndimage.distance_transform_edt(core)
        peaks = peak_local_max(dist, min_distance=max(2, int(round(1.5 * min_radius))),
                               threshold_abs=min_radius, exclude_border=False)
        heights.extend(dist[tuple(peaks.T)])
    return float(np.pi * np.median(heights) ** 2) if heights else float(np.median(areas))


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def watershed_split(component: np.ndarray, radius: float) -> list[np.ndarray]:
    """Step 2 on one component; [component] if it does not split."""
    from skimage.feature import peak_local_max
    from skimage.segmentation import watershed

    dist = ndimage.distance_transform_edt(component)
    # Seeds: distance maxima of a sizeable fraction of an instance radius, about a radius apart.
    peaks = peak_local_max(dist, min_distance=max(int(0.7 * radius), 2),
                           threshold_abs=0.35 * radius, labels=component.astype(np.int32),
                           exclude_border=False)
    if len(peaks) < 2:
        return [component]
    markers = np.zeros(component.shape, np.int32)
    markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
    labels = watershed(-dist, markers, mask=component)
    return [labels == k for k in range(1, len(peaks) + 1) if (labels == k).any()]


def _touching(parts: list[np.ndarray]) -> set[tuple[int, int]]:
    """Pairs (a < b) of parts that share a boundary (8-neighbours)."""
    labels = np.zeros(parts[0].shape, np.int32)
    for k, part in enumerate(parts):
        labels[part] = k + 1
    grown = cv2.dilate(labels.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
    pairs = set()
    for a, b in zip(labels[labels > 0], grown[labels > 0]):
        if a != b and b > 0:
            pairs.add((min(a, b) - 1, max(a, b) - 1))
    return pairs


def merge_parts(parts: list[np.ndarray], typical: float, max_area: float, min_solidity: float
                ) -> list[np.ndarray]:
    """Step 3: merge touching parts, the most convex union first, while the union is at most
    ``max_area`` typical areas and its solidity (holes filled) at least ``min_solidity``."""
    parts = list(parts)
    while len(parts) > 1:
        best, best_pair = min_solidity, None
        for a, b in _touching(parts):
            union = parts[a] | parts[b]
            if union.sum() > max_area * typical:
                continue
            s = solidity(ndimage.binary_fill_holes(union))
            if s >= best:
                best, best_pair = s, (a, b)
        if best_pair is None:
            break
        a, b = best_pair
        parts[a] = parts[a] | parts[b]
        del parts[b]
    return parts


def edge_strength(lightness: np.ndarray, noise: float, blur_px: float) -> np.ndarray:
    """(H, W) lightness gradient per pixel (Gaussian-smoothed by ``blur_px``) in units of the
    support's noise ``noise`` (its robust sigma of L)."""
    smooth = cv2.GaussianBlur(lightness.astype(np.float32), (0, 0), blur_px)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0) / 8.0  # the Sobel kernel sums to 8 per pixel step
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1) / 8.0
    return np.hypot(gx, gy) / max(noise, 1e-6)


def edge_split(component: np.ndarray, strength: np.ndarray, radius: float, edge: float,
               weight: float) -> list[np.ndarray]:
    """A component the distance transform could not split: seeds at the distance maxima of the
    component cut along its edges (``strength`` >= ``edge``), flooded over the component on
    the edge strength plus the negated distance; [component] if it does not split."""
    from skimage.feature import peak_local_max
    from skimage.segmentation import watershed

    cut = component & (strength < edge)
    cut = cv2.morphologyEx(cut.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    dist = ndimage.distance_transform_edt(cut)
    peaks = peak_local_max(dist, min_distance=max(int(0.7 * radius), 2), threshold_abs=0.35 * radius,
                           labels=ndimage.label(cut)[0], exclude_border=False)
    if len(peaks) < 2:
        return [component]
    markers = np.zeros(component.shape, np.int32)
    markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
    elevation = weight * np.minimum(strength / edge, 2.0) - dist / radius
    labels = watershed(elevation, markers, mask=component)
    return [labels == k for k in range(1, len(peaks) + 1) if (labels == k).any()]
