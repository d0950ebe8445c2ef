"""Lateral translation correction from the masks, before the first step (not in the paper).

An initial translation off by a good part of an object (the XYZ protocol's 30 mm is more than a
die) leaves a rendered instance and its photographed silhouette barely overlapping, and the
photometric gradients of a sharp texture then point anywhere. The masks say where each instance
is in the image: moving each instance parallel to the image plane (its depth kept) until the
projection of the object's centre falls on the centroid of its mask removes the lateral part of
the error in closed form. The depth part stays for the optimisation (it changes a silhouette's
size by a few per cent, which the mask term corrects).

The centroid of a silhouette is the projection of the object's centre up to the perspective and
shape asymmetry of the object (well under a pixel for a compact object ~50 px across); the
amodal mask is used where the scene has it, since occlusion moves a visible mask's centroid. With
visible masks only, an instance whose mask touches another instance's may be occluded, and is
left as it is.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

log = logging.getLogger("moomins")


@dataclass(frozen=True)
class Centring:
    """The result of :func:`centre_translations_on_masks`."""

    t: np.ndarray  # (J, 3) the corrected translations of T_c_o
    shift_px: np.ndarray  # (J,) how far each instance's projected centre moved, pixels (0: left as it was)
    used: np.ndarray  # (J,) bool: the instances that were moved


def mask_centroids(masks: np.ndarray) -> np.ndarray:
    """(J, 2) pixel coordinates (x, y; pixel-centre convention, integer = centre) of each mask's
    centroid; NaN for an empty mask."""
    J = masks.shape[0]
    out = np.full((J, 2), np.nan)
    ys, xs = np.mgrid[0:masks.shape[1], 0:masks.shape[2]]
    for j in range(J):
        m = masks[j]
        area = m.sum()
        if area > 0:
            out[j] = (xs[m].mean(), ys[m].mean())
    return out


def touching_other_instances(visible: np.ndarray) -> np.ndarray:
    """(J,) bool: the visible mask, grown by one pixel, meets another instance's visible mask."""
    union = visible.sum(0)
    out = np.zeros(visible.shape[0], dtype=bool)
    for j in range(visible.shape[0]):
        grown = ndimage.binary_dilation(visible[j])
        out[j] = bool(((union - visible[j]) > 0)[grown].any())
    return out


def centre_translations_on_masks(R: np.ndarray, t: np.ndarray, K: np.ndarray, centre: np.ndarray,
                                 visible: np.ndarray, amodal: np.ndarray | None) -> Centring:
    """Move each instance parallel to the image plane so that its centre projects on its mask's centroid.

    Args:
        R, t: (J, 3, 3), (J, 3) the initial T_c_o.
        K: (3, 3) intrinsics (pixel-centre convention).
        centre: (3,) the object's centre in the object frame (the initial sphere's centre, the
            point cloud's mean).
        visible: (J, H, W) bool visible masks; amodal: the amodal ones, or None when unknown.
    """
    R, t, K = np.asarray(R, float), np.asarray(t, float), np.asarray(K, float)
    masks = amodal if amodal is not None else visible
    usable = np.ones(len(t), dtype=bool) if amodal is not None else ~touching_other_instances(visible)
    target = mask_centroids(masks)
    usable &= np.isfinite(target).all(1)
    p = np.einsum("jab,b->ja", R, np.asarray(centre, float)) + t  # the centre in the camera frame
    usable &= p[:, 2] > 0
    new_t, shift = t.copy(), np.zeros(len(t))
    Kinv = np.linalg.inv(K)
    for j in np.flatnonzero(usable):
        z = p[j, 2]
        q = z * (Kinv @ np.array([target[j, 0], target[j, 1], 1.0]))  # the centroid's ray at depth z
        new_t[j] = t[j] + (q - p[j])
        projected = K @ p[j]
        shift[j] = float(np.hypot(*(projected[:2] / projected[2] - target[j])))
    return Centring(new_t, shift, usable)


__all__ = ["Centring", "centre_translations_on_masks", "mask_centroids", "touching_other_instances"]
