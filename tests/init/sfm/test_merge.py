"""Merging models that share instances (moomins.init.sfm.merge)."""

from __future__ import annotations

import numpy as np

from moomins.geometry import rotation_angle_deg
from moomins.init.sfm.depth_flip import mirror_model
from moomins.init.sfm.merge import merge_into
from moomins.init.sfm.unregistered import chordal_mean
from tests.init.sfm.world import make_world, random_rotation


def test_models_sharing_instances_merge_into_one_frame() -> None:
    model, _ = make_world()
    a = model.drop_instances({8, 9, 10, 11})
    b = model.drop_instances({0, 1, 2, 3, 4})  # shares 5, 6, 7
    # B in another frame: X_b = s Q^T (X - tau) (a similarity of the object frame).
    rng = np.random.default_rng(1)
    Q, s, tau = random_rotation(rng), 2.5, np.array([1.0, -2.0, 0.5])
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
    model, _ = make_world()
    a = model.drop_instances({8, 9, 10, 11})
    b = mirror_model(model.drop_instances({0, 1, 2, 3, 4}))
    assert merge_into(a, b) is None


def test_the_chordal_mean_of_noisy_copies_is_the_rotation_and_of_none_the_identity() -> None:
    rng = np.random.default_rng(4)
    truth = random_rotation(rng)
    noisy = [truth + rng.normal(0.0, 0.01, (3, 3)) for _ in range(50)]
    mean = chordal_mean(noisy)
    assert np.allclose(mean @ mean.T, np.eye(3)) and np.linalg.det(mean) > 0
    assert rotation_angle_deg(mean @ truth.T) < 0.5
    assert np.array_equal(chordal_mean([]), np.eye(3))
