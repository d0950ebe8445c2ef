"""Adjustment of a planar group's poses with its matched points held on one plane.

A bundle adjustment with free 3D points makes a flat group worse (measured on the box dev
scene 00: median 4 → 8 degrees, the other face group 7 → 26): seen almost affinely, every
point's depth is nearly free, and each instance slides towards the mirror pose of the
planar-pose ambiguity. Here the points are not unknowns: a keypoint of instance i is
back-projected onto the face plane n_o . X = 0 of the object frame (n_o the group's face
normal, the plane through the object's centre) and projected into instance j, and the
residual is its distance to the matched keypoint, both ways. Only the perspective of the
plane then moves the poses. Unknowns: every instance's rotation (a rotation vector applied
on the left of its start) and translation; the gauge (in-plane turn, in-plane shift, scale)
is fixed by the root instance, whose translation is held and whose rotation may only tilt
(no turn about its face normal). Levenberg-Marquardt (scipy's MINPACK, squared loss) on
the homographies' RANSAC inliers: on the box dev scene 00 it reaches the minimum that a
trust-region solver with a soft-L1 loss stops short of (median 1.8 against 12 degrees) in
a tenth of the time.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from moomins.init.sfm.features import InstanceFeatures


def plane_points(R: np.ndarray, t: np.ndarray, face: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Object-frame points (M, 3) where normalised camera rays (M, 3) meet the face plane
    face . X = 0 of instances at poses R (M, 3, 3), t (M, 3) (or one pose for all rays)."""
    R = np.broadcast_to(R, (len(rays), 3, 3))
    t = np.broadcast_to(t, (len(rays), 3))
    n_c = R @ face  # the plane in the camera: n_c . X = n_c . t
    along = np.einsum("mk,mk->m", rays, n_c)
    lam = np.einsum("mk,mk->m", n_c, t) / np.where(np.abs(along) < 1e-12, 1e-12, along)
    return np.einsum("mk,mkl->ml", rays * lam[:, None] - t, R)  # R^T (X_c - t)


def _transfer(R: np.ndarray, t: np.ndarray, face: np.ndarray, src: np.ndarray, dst: np.ndarray,
              rays: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (M, 2) in instances dst of the rays (M, 3) of instances src through the face
    plane; R (N, 3, 3), t (N, 3) the poses, src, dst (M,) indices into them."""
    cam = np.einsum("mkl,ml->mk", R[dst], plane_points(R[src], t[src], face, rays)) + t[dst]
    z = np.where(np.abs(cam[:, 2]) < 1e-12, 1e-12, cam[:, 2])
    return (cam[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]


def adjust_on_plane(R: dict[int, np.ndarray], t: dict[int, np.ndarray], n_o: np.ndarray, root: int,
                    pairs: dict[tuple[int, int], np.ndarray], features: list[InstanceFeatures],
                    K: np.ndarray, max_evaluations: int = 2000,
                    ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], float]:
    """(rotations, translations, median residual px) after the adjustment (module docstring).

    pairs: {(i, j): inlier matches (M, 2)} between instances of the group (all of them: the
    perspective signal is weak, and 40 per pair left the box scene 00 at 12 degrees)."""
    nodes = sorted(R)
    slot = {j: k for k, j in enumerate(nodes)}
    Kinv = np.linalg.inv(K)
    n_root = R[root] @ n_o
    tilt_axes = np.linalg.svd(n_root[None])[2][1:]  # two axes perpendicular to the normal
    src, dst, rays, target = [], [], [], []
    for (i, j), m in pairs.items():
        if i not in slot or j not in slot:
            continue
        for a, b, ka, kb in ((i, j, m[:, 0], m[:, 1]), (j, i, m[:, 1], m[:, 0])):
            src.append(np.full(len(m), slot[a]))
            dst.append(np.full(len(m), slot[b]))
            rays.append(np.c_[features[a].xy[ka], np.ones(len(m))] @ Kinv.T)
            target.append(features[b].xy[kb])
    if not src:
        return dict(R), dict(t), float("nan")
    src, dst, rays, target = (np.concatenate(v) for v in (src, dst, rays, target))
    R0 = np.array([R[j] for j in nodes])
    t0 = np.array([t[j] for j in nodes])
    k_root = slot[root]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = x.reshape(-1, 6).copy()
        x[k_root, :3] = tilt_axes.T @ x[k_root, :2]  # the root only tilts ...
        x[k_root, 3:] = 0.0  # ... and stays where it is
        return Rotation.from_rotvec(x[:, :3]).as_matrix() @ R0, t0 + x[:, 3:]

    def residuals(x: np.ndarray) -> np.ndarray:
        Rs, ts = unpack(x)
        return (_transfer(Rs, ts, n_o, src, dst, rays, K) - target).ravel()

    result = least_squares(residuals, np.zeros(6 * len(nodes)), method="lm", max_nfev=max_evaluations,
                           x_scale="jac")
    Rs, ts = unpack(result.x)
    error = float(np.median(np.linalg.norm(result.fun.reshape(-1, 2), axis=1)))
    return {j: Rs[slot[j]] for j in nodes}, {j: ts[slot[j]] for j in nodes}, error
