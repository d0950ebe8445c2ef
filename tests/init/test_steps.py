"""The geometric steps of init=sfm on synthetic models with known truth (no mapping):
the depth flip, PnP registration, merging, the metric scale and the pose guesses."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.errors import ConfigError
from moomins.geometry import rotation_angle_deg
from moomins.init.features import InstanceFeatures
from moomins.init.flip import front_fraction, mirror_model, observed_front_fraction, resolve_model_flip
from moomins.init.guess import guess_poses, in_plane_angle, rotation_about_optical_axis
from moomins.init.merge import merge_into
from moomins.init.model import SfMModel, project
from moomins.init.pnp import PnPOptions, PointIndex, register
from moomins.init.scale import cloud_diameter, metric_scale, support_plane

K = np.array([[750.0, 0.0, 319.5], [0.0, 750.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _world(J: int = 12, P: int = 400, seed: int = 0):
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
        R[j] = _random_rotation(rng)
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


def _relative_errors(a: SfMModel, b: SfMModel) -> np.ndarray:
    """Rotation errors (deg) of b's relative rotations R_i R_0^T against a's."""
    js = sorted(set(a.R) & set(b.R))
    ref = js[0]
    return np.array([rotation_angle_deg((b.R[j] @ b.R[ref].T) @ (a.R[j] @ a.R[ref].T).T) for j in js])


def test_the_mirror_explains_the_images_but_sees_the_far_side() -> None:
    model, features = _world()
    mirror = mirror_model(model)
    for j in model.R:
        sel = model.obs_instance == j
        uv, z = project(K, mirror.R[j], mirror.t[j], mirror.points[model.obs_point[sel]])
        assert (z > 0).all() and np.abs(uv - features[j].xy[model.obs_keypoint[sel]]).max() < 2.0
        assert np.allclose(mirror.R[j] @ mirror.R[j].T, np.eye(3)) and np.linalg.det(mirror.R[j]) > 0
    f, fm = front_fraction(model), front_fraction(mirror)
    assert min(f.values()) > 0.9 and max(fm.values()) < 0.1
    assert _relative_errors(model, mirror).max() > 20  # the mirror's poses are really different


def test_resolve_model_flip_returns_the_true_side_from_either_start() -> None:
    model, features = _world()
    for start in (model, mirror_model(model)):
        chosen, decision = resolve_model_flip(start, K, W, H, features)
        assert decision.evidence == "visibility"
        assert _relative_errors(model, chosen).max() < 1e-6
        assert observed_front_fraction(chosen) > 0.9


def test_pnp_registers_an_instance_against_the_model() -> None:
    model, features = _world()
    held_out = 5
    known = model.drop_instances({held_out})
    registration = register(features[held_out], PointIndex(known, features), known, K, W, H,
                            PnPOptions(context_max=None))
    assert registration is not None and registration.inliers >= 50
    assert rotation_angle_deg(registration.R @ model.R[held_out].T) < 0.5
    assert np.linalg.norm(registration.t - model.t[held_out]) < 0.3


def test_models_sharing_instances_merge_into_one_frame() -> None:
    model, _ = _world()
    a = model.drop_instances({8, 9, 10, 11})
    b = model.drop_instances({0, 1, 2, 3, 4})  # shares 5, 6, 7
    # B in another frame: X_b = s Q^T (X - tau) (a similarity of the object frame).
    rng = np.random.default_rng(1)
    Q, s, tau = _random_rotation(rng), 2.5, np.array([1.0, -2.0, 0.5])
    b2 = b.copy()
    b2.points = (b.points - tau) @ Q / s
    for j in b.R:
        b2.R[j] = b.R[j] @ Q
        b2.t[j] = (b.t[j] + b.R[j] @ tau) / s
    merged, info = merge_into(a, b2)
    assert info["shared"] == 3 and sorted(info["added"]) == [8, 9, 10, 11]
    assert abs(info["scale"] - s) < 1e-6
    for j in range(12):
        assert rotation_angle_deg(merged.R[j] @ model.R[j].T) < 1e-4
        assert np.linalg.norm(merged.t[j] - model.t[j]) < 1e-6


def test_merging_refuses_disagreeing_models() -> None:
    model, _ = _world()
    a = model.drop_instances({8, 9, 10, 11})
    b = mirror_model(model.drop_instances({0, 1, 2, 3, 4}))
    assert merge_into(a, b) is None


def test_metric_scale_from_the_object_diameter_and_the_support_plane() -> None:
    rng = np.random.default_rng(2)
    points = rng.normal(size=(2000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    assert abs(cloud_diameter(points, np.zeros(3)) - 2.0) < 0.01
    J = 10
    R = np.stack([rotation_about_optical_axis(a) for a in rng.uniform(0, 6, J)])
    t = np.c_[rng.uniform(-5, 5, (J, 2)), np.full(J, 30.0)]
    n, h = support_plane(R, t, points)
    assert abs(abs(n[2]) - 1) < 1e-9 and n[2] > 0 and abs(h - 31.0) < 0.01
    factor, report = metric_scale({"plane_distance": 620.0}, R, t, points, np.zeros(3))
    assert abs(factor - 20.0) < 0.01 and report["units"] == "mm"
    factor, report = metric_scale({"object_diameter": 40.0}, R, t, points, np.zeros(3))
    assert abs(factor - 20.0) < 0.2
    assert metric_scale({}, R, t, points, np.zeros(3)) == (1.0, {"prior": None, "units": "sfm"})
    with pytest.raises(ConfigError, match="not both"):
        metric_scale({"plane_distance": 1.0, "object_diameter": 1.0}, R, t, points, np.zeros(3))


def test_guesses_use_the_in_plane_rotation_of_a_matched_instance() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(100, 140, (30, 2))
    angle = np.radians(30.0)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    moved = (xy - 120) @ rot.T + [300, 200]
    a = InstanceFeatures(xy, np.ones(30), np.zeros(30), np.zeros((30, 128), np.float32), np.zeros((30, 3), np.float32), 1.0)
    b = InstanceFeatures(moved, np.ones(30), np.zeros(30), np.zeros((30, 128), np.float32), np.zeros((30, 3), np.float32), 1.0)
    matches = np.c_[np.arange(30), np.arange(30)]
    assert abs(in_plane_angle(a, b, matches) - angle) < 1e-6
    masks = np.zeros((2, H, W), bool)
    masks[0, 100:141, 100:141] = True
    masks[1, 180:221, 280:321] = True
    R0 = _random_rotation(rng)
    guess = guess_poses([1], {0: R0}, {0: np.array([0.0, 0.0, 30.0])},
                        K, masks, [a, b], {(0, 1): matches})
    R1, t1, how = guess[1]
    assert "instance 0" in how and rotation_angle_deg(R1 @ (rotation_about_optical_axis(angle) @ R0).T) < 1e-3
    uv, _ = project(K, np.eye(3), t1, np.zeros((1, 3)))
    assert np.allclose(uv[0], [300, 200], atol=0.6) and abs(t1[2] - 30.0) < 1e-6
