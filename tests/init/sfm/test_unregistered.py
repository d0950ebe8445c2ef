"""Best-guess poses for unregistered instances (moomins.init.sfm.unregistered)."""

from __future__ import annotations

import numpy as np

from moomins.geometry import rotation_angle_deg
from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.reconstruction import project
from moomins.init.sfm.unregistered import guess_poses, in_plane_angle, rotation_about_optical_axis
from tests.init.sfm.world import H, K, W, random_rotation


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
    R0 = random_rotation(rng)
    guess = guess_poses([1], {0: R0}, {0: np.array([0.0, 0.0, 30.0])},
                        K, masks, [a, b], {(0, 1): matches})
    R1, t1, how = guess[1]
    assert "instance 0" in how and rotation_angle_deg(R1 @ (rotation_about_optical_axis(angle) @ R0).T) < 1e-3
    uv, _ = project(K, np.eye(3), t1, np.zeros((1, 3)))
    assert np.allclose(uv[0], [300, 200], atol=0.6) and abs(t1[2] - 30.0) < 1e-6
