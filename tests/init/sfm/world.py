"""A synthetic SfM world with known truth for the tests of the geometric steps (no mapping):
points on a unit sphere seen by instances at known poses, with exact keypoints."""

from __future__ import annotations

import numpy as np

from moomins.geometry import rotation_angle_deg
from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.reconstruction import SfMModel, project

K = np.array([[750.0, 0.0, 319.5], [0.0, 750.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_world(J: int = 12, P: int = 400, seed: int = 0) -> tuple[SfMModel, list[InstanceFeatures]]:
    """Points on a unit sphere, J instances at depth 30 spread over the image, each observing
    the points facing its camera; features are the exact projections with one random
    descriptor per point."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(P, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    descriptors = rng.random((P, 128)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    R, t, features = {}, {}, []
    op, oi, ok = [], [], []
    for j in range(J):
        R[j] = random_rotation(rng)
        t[j] = np.array([rng.uniform(-8, 8), rng.uniform(-6, 6), 30.0])
        cam = points @ R[j].T + t[j]
        normal = points @ R[j].T
        visible = np.flatnonzero((normal * -cam).sum(axis=1) > 0)
        uv, _ = project(K, R[j], t[j], points[visible])
        features.append(InstanceFeatures(uv, np.full(len(uv), 2.0), np.zeros(len(uv)), descriptors[visible],
                                         np.zeros((len(uv), 3), np.float32), 1.0))
        op += visible.tolist()
        oi += [j] * len(visible)
        ok += list(range(len(visible)))
    model = SfMModel(R=R, t=t, points=points, obs_point=np.array(op), obs_instance=np.array(oi),
                     obs_keypoint=np.array(ok), source="truth")
    return model, features


def relative_errors(a: SfMModel, b: SfMModel) -> np.ndarray:
    """Rotation errors (deg) of b's relative rotations R_i R_0^T against a's."""
    js = sorted(set(a.R) & set(b.R))
    ref = js[0]
    return np.array([rotation_angle_deg((b.R[j] @ b.R[ref].T) @ (a.R[j] @ a.R[ref].T).T) for j in js])
