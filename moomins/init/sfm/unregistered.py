"""Best-guess poses for the instances no model could register, and the poses' common frame.

The refinement removes outlying instances robustly, but it needs a pose for every instance.
Rotation: an instance matched (verified) to a registered one is most likely the same side up
with another in-plane angle (objects resting on a face), so its rotation is the registered
instance's composed with the in-image rotation of the 2D similarity between their matches;
otherwise the median rotation of the registered instances (chordal mean). Translation: the
ray through the mask centroid, at the depth the mask's size implies relative to the
registered instances (apparent size ~ 1 / depth).
"""

from __future__ import annotations

import cv2
import numpy as np

from moomins.init.sfm.features import InstanceFeatures


def mask_geometry(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (J, 2) (x, y) and areas (J,) of the masks."""
    J = len(masks)
    centroids = np.zeros((J, 2))
    areas = np.zeros(J)
    for j, mask in enumerate(masks):
        ys, xs = np.nonzero(mask)
        centroids[j] = xs.mean(), ys.mean()
        areas[j] = len(xs)
    return centroids, areas


def rotation_about_optical_axis(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def chordal_mean(rotations: list[np.ndarray]) -> np.ndarray:
    """The rotation closest (Frobenius) to the sum of ``rotations``; the identity for none.
    Also the frame rotation between merged models (:mod:`.merge`)."""
    if not rotations:
        return np.eye(3)
    U, _, Vt = np.linalg.svd(np.sum(rotations, axis=0))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def in_plane_angle(a: InstanceFeatures, b: InstanceFeatures, matches: np.ndarray) -> float | None:
    """Image rotation (radians) taking instance a's matched keypoints to b's; None if the
    2D similarity is not supported by at least 6 inliers."""
    if len(matches) < 6:
        return None
    src = a.xy[matches[:, 0]].astype(np.float32)
    dst = b.xy[matches[:, 1]].astype(np.float32)
    M, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=3.0)
    if M is None or inliers is None or int(inliers.sum()) < 6:
        return None
    return float(np.arctan2(M[1, 0], M[0, 0]))


def guess_poses(missing: list[int], R: dict[int, np.ndarray], t: dict[int, np.ndarray],
                K: np.ndarray, masks: np.ndarray, features: list[InstanceFeatures],
                matches: dict[tuple[int, int], np.ndarray], default_depth: float = 1.0,
                ) -> dict[int, tuple[np.ndarray, np.ndarray, str]]:
    """{j: (R_j, t_j, how)} for every instance in ``missing`` (module docstring)."""
    centroids, areas = mask_geometry(masks)
    registered = sorted(R)
    if registered:
        size_depth = np.median([t[i][2] * np.sqrt(areas[i]) for i in registered])
        fallback = chordal_mean([R[i] for i in registered])
    else:
        size_depth = default_depth * np.sqrt(np.median(areas))
        fallback = np.eye(3)
    Kinv = np.linalg.inv(K)
    out = {}
    for j in missing:
        best, best_count = None, 0
        for i in registered:
            m = matches.get((min(i, j), max(i, j)))
            if m is not None and len(m) > best_count:
                best, best_count = i, len(m)
        rotation, how = fallback, "mean rotation"
        if best is not None:
            m = matches[(min(best, j), max(best, j))]
            a, b = (best, j) if best < j else (j, best)
            angle = in_plane_angle(features[a], features[b], m)
            if angle is not None:
                # angle maps a → b; we need best → j.
                angle = angle if a == best else -angle
                rotation = rotation_about_optical_axis(angle) @ R[best]
                how = f"in-plane rotation of instance {best}"
        depth = size_depth / np.sqrt(areas[j])
        translation = depth * (Kinv @ np.array([centroids[j][0], centroids[j][1], 1.0]))
        out[j] = (rotation, translation, how)
    return out


def recentre(R: dict[int, np.ndarray], t: dict[int, np.ndarray], points: np.ndarray,
             centre: np.ndarray) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Translations and points for the object frame moved to ``centre`` (X' = X - c)."""
    return {j: t[j] + R[j] @ centre for j in t}, points - centre
