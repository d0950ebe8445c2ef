"""Registering instances into a model by 2D-3D matching and absolute pose (PnP).

COLMAP registers an instance only through the instances it is matched to. An instance that
missed the view graph (few pairwise matches) or landed in another, smaller model is still a
view of the same object: its keypoints are matched against the descriptors of ALL
observations of the model's points (a point seen from several sides has several), with the
ratio test taken between different points and the same appearance gate as the pairwise
matching; the pose follows from LO-RANSAC P3P and a non-linear refinement (pycolmap). A pose
is accepted with at least ``min_inliers`` inliers and ``min_inlier_ratio`` of the matches.

With a model that covers the object, the points an instance sees are not coplanar, and its
pose has no flip ambiguity (a rigid point set has one orthographic pose); the alternative pose
of :func:`moomins.init.sfm.depth_flip.flip_instance` is still refined and compared when the inlier
points are nearly planar.

:func:`grow` alternates registration and bundle adjustment until no instance is added.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from moomins.init.sfm.depth_flip import flip_instance
from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.matching import context_vectors
from moomins.init.sfm.reconstruction import (COLMAP_OFFSET, SfMModel, bundle_adjust, colmap_camera, pose_arrays,
                                             project, reprojection_errors)


@dataclass
class PnPOptions:
    """``init.pnp``: registering instances by 2D-3D matches and PnP, and the bundle adjustments."""

    ratio: float = 0.85  # Lowe's ratio between the nearest and the nearest OTHER point
    context_max: float | None = 10.0  # the appearance gate (see matching); None: off
    max_error: float = 3.0  # RANSAC inlier threshold (px)
    min_inliers: int = 15  # acceptance: at least this many inliers ...
    min_inlier_ratio: float = 0.2  # ... and this fraction of the matches
    max_rounds: int = 4  # registration / bundle-adjustment rounds
    filter_error: float = 3.0  # observations with a larger reprojection error (px) are dropped after BA


@dataclass
class Registration:
    """The result of registering one instance: pose, inlier count, 2D-3D inliers."""

    R: np.ndarray
    t: np.ndarray
    inliers: int
    matches: int
    keypoints: np.ndarray
    points: np.ndarray
    planar: bool
    flipped: bool = False


class PointIndex:
    """The descriptors of every observation of a model, for matching a new instance to it."""

    def __init__(self, model: SfMModel, features: list[InstanceFeatures]) -> None:
        self.point = model.obs_point
        self.descriptors = np.concatenate(
            [features[j].descriptors[k][None] for j, k in zip(model.obs_instance, model.obs_keypoint)]
        ) if len(model.obs_point) else np.zeros((0, 128), np.float32)
        contexts = [context_vectors(features[j]) for j in range(len(features))]
        self.context = None
        if len(model.obs_point) and all(contexts[j] is not None for j in np.unique(model.obs_instance)):
            self.context = np.concatenate(
                [contexts[j][k][None] for j, k in zip(model.obs_instance, model.obs_keypoint)])

    def match(self, query: InstanceFeatures, options: PnPOptions) -> tuple[np.ndarray, np.ndarray]:
        """(keypoint indices, point indices) of the candidate 2D-3D matches of ``query``."""
        if len(query) == 0 or len(self.point) < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        distance = np.sqrt(np.maximum(2.0 - 2.0 * query.descriptors @ self.descriptors.T, 0.0))
        ctx = context_vectors(query)
        if options.context_max is not None and ctx is not None and self.context is not None:
            # Gate BEFORE the nearest neighbour: among the appearance-compatible observations.
            dc = np.sqrt(np.maximum((ctx ** 2).sum(1)[:, None] + (self.context ** 2).sum(1)[None]
                                    - 2.0 * ctx @ self.context.T, 0.0))
            distance = np.where(dc < options.context_max, distance, 4.0)
        best = distance.argmin(axis=1)
        first = distance[np.arange(len(query)), best]
        # Second nearest among observations of OTHER points.
        other = distance.copy()
        other[self.point[None, :] == self.point[best][:, None]] = np.inf
        second = other.min(axis=1)
        keep = (first < options.ratio * second) & (first < 2.0)
        keypoints = np.flatnonzero(keep)
        points = self.point[best[keep]]
        # One keypoint per point: the closest.
        order = np.argsort(first[keypoints])
        _, unique = np.unique(points[order], return_index=True)
        chosen = order[unique]
        return keypoints[chosen], points[chosen]


def _planarity(X: np.ndarray) -> float:
    """Smallest / largest singular value of the centred points (0 for a plane)."""
    if len(X) < 4:
        return 0.0
    s = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    return float(s[-1] / max(s[0], 1e-12))


def _refinement_options() -> Any:
    """pycolmap's absolute-pose refinement with the intrinsics fixed (the photo is calibrated)."""
    import pycolmap

    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = False
    refinement.refine_extra_params = False
    return refinement


def absolute_pose(xy: np.ndarray, X: np.ndarray, K: np.ndarray, width: int, height: int,
                  options: PnPOptions, seed: int = 0) -> dict[str, Any] | None:
    """pycolmap's LO-RANSAC P3P + refinement; None when it fails."""
    import pycolmap

    if len(xy) < 4:
        return None
    camera = colmap_camera(K, width, height)
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = float(options.max_error)
    estimation.ransac.random_seed = int(seed)
    result = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(xy + COLMAP_OFFSET, np.float64), np.ascontiguousarray(X, np.float64),
        camera, estimation, _refinement_options())
    return result


def _refine(xy: np.ndarray, X: np.ndarray, K: np.ndarray, width: int, height: int,
            R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose refinement from a given start (pycolmap), and its median reprojection error."""
    import pycolmap

    camera = colmap_camera(K, width, height)
    pose = pycolmap.Rigid3d(np.c_[R, t])
    mask = np.ones(len(xy), bool)
    out = pycolmap.refine_absolute_pose(pose, np.ascontiguousarray(xy + COLMAP_OFFSET, np.float64),
                                        np.ascontiguousarray(X, np.float64), mask, camera,
                                        _refinement_options())
    if out is not None:
        pose = out["cam_from_world"]
    R2, t2 = pose_arrays(pose)
    uv, z = project(K, R2, t2, X)
    error = float(np.median(np.where(z > 0, np.linalg.norm(uv - xy, axis=1), np.inf)))
    return R2, t2, error


def register(query: InstanceFeatures, index: PointIndex, model: SfMModel, K: np.ndarray,
             width: int, height: int, options: PnPOptions, seed: int = 0) -> Registration | None:
    """Register one instance into ``model``; None when the evidence is too weak."""
    keypoints, points = index.match(query, options)
    if len(keypoints) < options.min_inliers:
        return None
    xy, X = query.xy[keypoints], model.points[points]
    result = absolute_pose(xy, X, K, width, height, options, seed)
    if result is None:
        return None
    inlier = np.asarray(result["inlier_mask"], bool)
    count = int(inlier.sum())
    if count < options.min_inliers or count < options.min_inlier_ratio * len(keypoints):
        return None
    R, t = pose_arrays(result["cam_from_world"])
    planar = _planarity(X[inlier]) < 0.15
    flipped = False
    if planar:
        # Two poses explain a planar patch: refine the other one too and keep the better.
        R2, t2 = flip_instance(R, t, X[inlier])
        _, _, e1 = _refine(xy[inlier], X[inlier], K, width, height, R, t)
        R2, t2, e2 = _refine(xy[inlier], X[inlier], K, width, height, R2, t2)
        if e2 < e1:
            R, t, flipped = R2, t2, True
    return Registration(R, t, count, len(keypoints), keypoints[inlier], points[inlier], planar, flipped)


def add_registration(model: SfMModel, j: int, registration: Registration) -> SfMModel:
    """The model with instance j at its PnP pose, its inliers added to the points' tracks."""
    out = model.copy()
    out.R[j], out.t[j] = registration.R, registration.t
    n = len(registration.points)
    out.obs_point = np.concatenate([out.obs_point, registration.points])
    out.obs_instance = np.concatenate([out.obs_instance, np.full(n, j, np.int64)])
    out.obs_keypoint = np.concatenate([out.obs_keypoint, registration.keypoints])
    out.flags[j] = "pnp" + (" (flipped)" if registration.flipped else "")
    return out


def filter_model(model: SfMModel, K: np.ndarray, features: list[InstanceFeatures],
                 max_error: float) -> SfMModel:
    """Drop observations reprojecting worse than ``max_error`` px (and points left alone)."""
    errors = reprojection_errors(model, K, features)
    return model.keep_observations(errors < max_error)


def grow(model: SfMModel, features: list[InstanceFeatures], K: np.ndarray, width: int, height: int,
         options: PnPOptions, candidates: list[int] | None = None, seed: int = 0,
         ) -> tuple[SfMModel, dict[int, dict[str, Any]]]:
    """Register every candidate instance that the model can explain; bundle-adjust after each
    round. Returns the model and, per registered instance, what its registration found."""
    candidates = [j for j in (candidates if candidates is not None else range(len(features)))
                  if j not in model.R]
    log: dict[int, dict[str, Any]] = {}
    for _ in range(options.max_rounds):
        index = PointIndex(model, features)
        added = 0
        for j in list(candidates):
            registration = register(features[j], index, model, K, width, height, options, seed)
            if registration is None:
                continue
            model = add_registration(model, j, registration)
            log[j] = {"inliers": registration.inliers, "matches": registration.matches,
                      "planar": registration.planar, "flipped": registration.flipped}
            candidates.remove(j)
            added += 1
        if not added:
            break
        model = bundle_adjust(model, K, width, height, features)
        model = filter_model(model, K, features, options.filter_error)
    return model, log
