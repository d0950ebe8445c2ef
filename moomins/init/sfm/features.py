"""Keypoints of every instance: SIFT on an upsampled crop, mapped back to the full frame.

An instance covers 40-70 px; SIFT on the full frame finds a handful of keypoints on it, most on
the silhouette. On a crop upsampled so that the object is ``target_size`` px across it finds
several times more, inside the object. Each keypoint is mapped back to full-frame pixel
coordinates (OpenCV centres), so that every instance is an image of ONE shared camera.

**Affine-simulated views.** Instances resting on different faces see a given face of the
object frontally in one and inclined by ~60 degrees in another; SIFT does not match across
that. Each crop is therefore also described in ``tilt_angles`` views stretched by ``tilt``
along evenly spaced directions (the affine simulation of ASIFT), in which inclined faces look
frontal; their keypoints are mapped back to the crop. Measured on a 40-die scene: pairs of
instances with different faces up that share >= 10 correct matches went from 39 to 102 (4
directions, the default; 131 with 6), and all 40 dice registered within 5 degrees instead of
13 in the largest model. Keypoints of different views at
one location (within ``duplicate_px``) share a representative index (``rep``), so that one
location is one keypoint for the mapper.

Per keypoint we keep, besides the RootSIFT descriptor, the mean Lab colour around it and the
colour LAYOUT around it (:func:`_context`: the blurred Lab colour on an oriented 4 x 4 grid of
half-width ``context_object`` of the object's size). SIFT sees only intensity, and the faces of
a textured object related by a symmetry of its shape share intensity patterns (the same
numeral badge, the same stripes) but not colours; see :mod:`moomins.init.sfm.matching`.

Keypoints whose centre lies within ``erode_px`` of the silhouette are dropped: their descriptor
mixes object and support (or the fill colour), which no other instance shares.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from moomins.errors import ConfigError
from moomins.init.colour import to_lab


@dataclass
class SiftOptions:
    """``init.features``: SIFT on upsampled crops, simulated views and the colour descriptors."""

    target_size: float = 150.0  # object size (px) after upsampling the crop
    max_upsample: float = 6.0  # bound on the upsampling factor
    # SIFT contrastThreshold (OpenCV's default 0.04 is for sharp images; upsampled crops are smooth)
    contrast: float = 0.015
    edge: float = 10.0  # SIFT edgeThreshold
    layers: int = 3  # SIFT nOctaveLayers
    erode_px: float = 1.5  # keypoints closer to the silhouette are dropped (full-frame px)
    colour_radius: float = 1.5  # radius of the colour window, in keypoint scales
    max_keypoints: int = 2000  # per instance (the strongest kept); 0: all
    context_object: float = 0.2  # half-width of the colour-layout grid, fraction of the object size
    context_radius: float = 0.0  # ... or at least this many keypoint sizes
    context_grid: int = 4  # G x G cells
    tilt: float = 2.0  # affine-simulated views stretched by this factor (1.0: none) ...
    # ... along this many directions, so that faces inclined by ~60 deg match the same faces
    # seen frontally in other instances
    tilt_angles: int = 4
    tilt_max_keypoints: int = 250  # at most this many keypoints per simulated view
    duplicate_px: float = 1.0  # keypoints of different views this close are one location


@dataclass
class InstanceFeatures:
    """Features of one instance. N keypoints.

    xy (N, 2) float64 full-frame pixel coordinates; size (N,) keypoint diameter in full-frame px;
    angle (N,) degrees; descriptors (N, 128) float32 RootSIFT (unit L2 norm); colours (N, 3)
    float32 mean Lab (grey images: (N, 1) L) around each keypoint; upsample: the crop's factor.
    """

    xy: np.ndarray
    size: np.ndarray
    angle: np.ndarray
    descriptors: np.ndarray
    colours: np.ndarray
    upsample: float
    context: np.ndarray | None = None
    view: np.ndarray | None = None
    rep: np.ndarray | None = None

    def __len__(self) -> int:
        return int(len(self.xy))


def _root_sift(descriptors: np.ndarray) -> np.ndarray:
    """Hellinger-normalised SIFT (L1, square root): better matching than raw SIFT."""
    d = descriptors.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-7)
    d = np.sqrt(d)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-7)


def _window_means(values: np.ndarray, xy: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Mean of ``values`` (H, W, C) over the square of half-size ``radius`` around each xy."""
    H, W, C = values.shape
    integral = np.zeros((H + 1, W + 1, C), np.float64)
    integral[1:, 1:] = values.astype(np.float64).cumsum(0).cumsum(1)
    r = np.maximum(np.round(radius).astype(int), 1)
    x = np.round(xy[:, 0]).astype(int)
    y = np.round(xy[:, 1]).astype(int)
    x0, x1 = np.clip(x - r, 0, W), np.clip(x + r + 1, 0, W)
    y0, y1 = np.clip(y - r, 0, H), np.clip(y + r + 1, 0, H)
    total = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
    area = np.maximum((x1 - x0) * (y1 - y0), 1)[:, None]
    return (total / area).astype(np.float32)


def _context(lab: np.ndarray, pts: np.ndarray, sizes: np.ndarray, angles: np.ndarray,
             options: SiftOptions, object_size: float) -> np.ndarray:
    """Colour layout around each keypoint: the blurred Lab colour on an oriented G x G grid of
    half-width ``context_radius`` keypoint sizes, (N, G*G*C)."""
    G = options.context_grid
    half = np.maximum(options.context_radius * sizes, options.context_object * object_size)  # (N,)
    cell = 2 * half / G
    sigma = float(np.median(cell)) / 2
    blurred = cv2.GaussianBlur(lab, (0, 0), max(sigma, 0.5))
    if blurred.ndim == 2:
        blurred = blurred[:, :, None]
    g = (np.arange(G) + 0.5) / G * 2 - 1  # in [-1, 1]
    gx, gy = np.meshgrid(g, g)
    offsets = np.stack([gx.ravel(), gy.ravel()], 1)  # (G*G, 2)
    theta = np.radians(angles)
    c, s = np.cos(theta), np.sin(theta)
    ox = offsets[None, :, 0] * c[:, None] - offsets[None, :, 1] * s[:, None]
    oy = offsets[None, :, 0] * s[:, None] + offsets[None, :, 1] * c[:, None]
    mx = (pts[:, 0:1] + half[:, None] * ox).astype(np.float32)
    my = (pts[:, 1:2] + half[:, None] * oy).astype(np.float32)
    sampled = cv2.remap(blurred, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if sampled.ndim == 2:
        sampled = sampled[:, :, None]
    return sampled.reshape(len(pts), -1).astype(np.float32)


def instance_features(image: np.ndarray, mask: np.ndarray, options: SiftOptions,
                      sift: cv2.SIFT | None = None) -> InstanceFeatures:
    """SIFT features of the instance ``mask`` (H, W) bool in ``image`` (H, W, C) float32."""
    H, W = mask.shape
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ConfigError("instance_features got an empty mask")
    diameter = 2.0 * np.sqrt(len(xs) / np.pi)
    factor = float(np.clip(options.target_size / max(diameter, 1.0), 1.0, options.max_upsample))
    margin = int(np.ceil(4 + 0.1 * diameter))
    x0, x1 = max(xs.min() - margin, 0), min(xs.max() + margin + 1, W)
    y0, y1 = max(ys.min() - margin, 0), min(ys.max() + margin + 1, H)
    crop = image[y0:y1, x0:x1].astype(np.float32)
    crop_mask = mask[y0:y1, x0:x1]
    # Outside the mask: the instance's mean colour, so that the silhouette is a weak edge.
    fill = crop[crop_mask].mean(axis=0)
    crop = np.where(crop_mask[..., None], crop, fill[None, None, :])
    size = (int(round((x1 - x0) * factor)), int(round((y1 - y0) * factor)))
    up = cv2.resize(crop, size, interpolation=cv2.INTER_CUBIC)
    if up.ndim == 2:
        up = up[:, :, None]
    up = np.clip(up, 0.0, 1.0)
    # The keypoints must lie inside the eroded mask (in the upsampled crop).
    inner = crop_mask.astype(np.uint8)
    if options.erode_px > 0:
        inner = cv2.erode(inner, np.ones((3, 3), np.uint8), iterations=max(int(round(options.erode_px)), 0))
    inner_up = cv2.resize(inner, size, interpolation=cv2.INTER_NEAREST)
    sift = sift or cv2.SIFT_create(nfeatures=0, nOctaveLayers=options.layers,
                                   contrastThreshold=options.contrast, edgeThreshold=options.edge)
    parts = [_detect(up, inner_up, np.eye(2, 3), sift, options, diameter * factor, options.max_keypoints, 0)]
    for n, A in enumerate(_simulated_views(options, size), start=1):
        extent = _warped_extent(A, size)
        warped_size = (int(np.ceil(extent[0])), int(np.ceil(extent[1])))
        view = cv2.warpAffine(up, A, warped_size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if view.ndim == 2:
            view = view[:, :, None]
        view_mask = cv2.warpAffine(inner_up, A, warped_size, flags=cv2.INTER_NEAREST)
        # The stretched view shows the inclined faces at their frontal size: same context scale.
        parts.append(_detect(view, view_mask, A, sift, options, diameter * factor,
                             options.tilt_max_keypoints, n))
    pts = np.concatenate([p[0] for p in parts])
    sizes = np.concatenate([p[1] for p in parts])
    angles = np.concatenate([p[2] for p in parts])
    descriptors = np.concatenate([p[3] for p in parts]).reshape(-1, 128)
    colours = np.concatenate([p[4] for p in parts]).reshape(len(pts), -1)
    context = np.concatenate([p[5] for p in parts]).reshape(len(pts), -1)
    views = np.concatenate([p[6] for p in parts]).astype(np.int16)
    # Upsampled pixel centre p_up ↔ full-frame centre: (p_up + 0.5) / factor - 0.5 + crop origin.
    full = (pts + 0.5) / factor - 0.5 + np.array([x0, y0], np.float64)
    if len(full) == 0:
        colours = np.zeros((0, image.shape[2]), np.float32)
    return InstanceFeatures(full, sizes / factor, angles, descriptors, colours, factor, context, views,
                            _representatives(full, options.duplicate_px))


def _representatives(xy: np.ndarray, radius: float) -> np.ndarray:
    """(N,) index of the first keypoint (originals come first) within ``radius`` of each."""
    rep = np.arange(len(xy))
    if len(xy) < 2 or radius <= 0:
        return rep
    from scipy.spatial import cKDTree

    for i, j in sorted(cKDTree(xy).query_pairs(radius)):
        # i < j: j takes i's representative unless it already has an earlier one.
        if rep[i] < rep[j]:
            rep[j] = rep[i]
    return rep


def _simulated_views(options: SiftOptions, size: tuple[int, int]) -> list[np.ndarray]:
    """2x3 affine maps (upsampled crop → view) stretching by ``tilt`` along each direction.

    A face of the object inclined by θ to the image plane is foreshortened by cos θ along
    its tilt direction; the view stretched by 1 / cos θ along that direction shows it as if
    frontal, so that it matches the same face seen frontally in another instance (affine
    simulation, as ASIFT does it)."""
    if options.tilt <= 1.0 or options.tilt_angles <= 0:
        return []
    out = []
    w, h = size
    for k in range(options.tilt_angles):
        phi = np.pi * k / options.tilt_angles
        c, s = np.cos(phi), np.sin(phi)
        Rot = np.array([[c, s], [-s, c]])
        A = Rot.T @ np.diag([options.tilt, 1.0]) @ Rot
        corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64) @ A.T
        shift = -corners.min(axis=0)
        out.append(np.c_[A, shift])
    return out


def _warped_extent(A: np.ndarray, size: tuple[int, int]) -> tuple[float, float]:
    w, h = size
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64) @ A[:, :2].T + A[:, 2]
    return float(corners[:, 0].max()) + 1, float(corners[:, 1].max()) + 1


def _detect(view: np.ndarray, mask: np.ndarray, A: np.ndarray, sift: cv2.SIFT, options: SiftOptions,
            object_size: float, limit: int, index: int) -> tuple[np.ndarray, ...]:
    """SIFT in one (possibly simulated) view; keypoints mapped back into the upsampled crop.

    Returns pts (N,2), sizes, angles, RootSIFT descriptors, colours, contexts, view index."""
    grey = view[..., 0] if view.shape[2] == 1 else cv2.cvtColor(view, cv2.COLOR_RGB2GRAY)
    grey8 = (np.clip(grey, 0, 1) * 255.0 + 0.5).astype(np.uint8)
    keypoints, descriptors = sift.detectAndCompute(grey8, mask)
    C = view.shape[2]
    if descriptors is None or not keypoints:
        return (np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128), np.float32),
                np.zeros((0, C), np.float32), np.zeros((0, options.context_grid ** 2 * C), np.float32),
                np.zeros(0, np.int16))
    pts = np.array([k.pt for k in keypoints], np.float64)
    sizes = np.array([k.size for k in keypoints], np.float64)
    angles = np.array([k.angle for k in keypoints], np.float64)
    response = np.array([k.response for k in keypoints], np.float64)
    if limit and len(pts) > limit:
        keep = np.argsort(-response)[:limit]
        pts, sizes, angles, descriptors = pts[keep], sizes[keep], angles[keep], descriptors[keep]
    lab = to_lab(view)
    colours = _window_means(lab, pts, options.colour_radius * 0.5 * sizes)
    context = _context(lab, pts, sizes, angles, options, object_size)
    M = A[:, :2]
    back = (pts - A[:, 2]) @ np.linalg.inv(M).T
    scale = 1.0 / np.sqrt(abs(np.linalg.det(M)))
    return (back, sizes * scale, angles, _root_sift(descriptors), colours, context,
            np.full(len(pts), index, np.int16))


def extract_features(image: np.ndarray, masks: np.ndarray, options: SiftOptions | None = None,
                     ) -> list[InstanceFeatures]:
    """Features of every instance (masks (J, H, W) bool), in mask order."""
    options = options or SiftOptions()
    sift = cv2.SIFT_create(nfeatures=0, nOctaveLayers=options.layers,
                           contrastThreshold=options.contrast, edgeThreshold=options.edge)
    return [instance_features(image, mask, options, sift) for mask in masks]
