"""The planar path on synthetic planes with known poses: homography decomposition, the choice
among its solutions, the rotation graph and the adjustment on the plane."""

from __future__ import annotations

import numpy as np

from moomins.geometry import rotation_angle_deg
from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.planar import PlanarOptions, instance_normals, planar_pairs, relative_rotations
from moomins.init.sfm.plane_adjust import adjust_on_plane
from moomins.init.sfm.rotation_graph import average_rotations, components
from tests.init.sfm.world import K, random_rotation


def _axis_angle(axis: np.ndarray, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _plane_world(J: int, seed: int, distance: float = 10.0, floor_tilt: float = 15.0, noise_px: float = 0.0):
    """Packs lying on one floor (tilted by ``floor_tilt`` about the camera's x axis), each
    showing its textured top face (z = 0 in the object frame, 2 units across) turned by its
    own angle, spread over the image at ``distance``; exact (or noisy) keypoints, every pair
    matched."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-1, 1, (300, 2)), np.zeros(300)]
    R, t, features = {}, {}, []
    for j in range(J):
        # +z of the object towards the camera (-z of the camera), then the floor's tilt.
        R[j] = _axis_angle([1.0, 0.0, 0.0], 180.0 + floor_tilt) @ _axis_angle([0, 0, 1.0], 50.0 * j)
        t[j] = np.r_[rng.uniform(-0.35, 0.35) * distance, rng.uniform(-0.25, 0.25) * distance, distance]
        cam = X @ R[j].T + t[j]
        uv = cam[:, :2] / cam[:, 2:] @ K[:2, :2].T + K[:2, 2] + rng.normal(0, noise_px, (len(X), 2))
        features.append(InstanceFeatures(uv, np.full(len(X), 2.0), np.zeros(len(X)),
                                         np.zeros((len(X), 128), np.float32), np.zeros((len(X), 3), np.float32), 1.0))
    every = np.c_[np.arange(len(X)), np.arange(len(X))]
    matches = {(i, j): every.copy() for i in range(J) for j in range(i + 1, J)}
    return R, t, features, matches


def test_one_of_the_homography_solutions_is_the_relative_rotation_and_consistency_picks_it() -> None:
    R, t, features, matches = _plane_world(J=5, seed=0)
    options = PlanarOptions()
    pairs, tested = planar_pairs(features, matches, K, options)
    assert tested == len(matches)
    assert set(pairs) == set(matches)  # every pair is planar
    ambiguous = 0
    for (i, j), pair in pairs.items():
        errors = sorted(rotation_angle_deg(Rk @ (R[j] @ R[i].T).T) for Rk, _ in pair.solutions)
        assert errors[0] < 0.1
        ambiguous += len(errors) > 1 and errors[1] > 5.0
    assert ambiguous >= 1  # visibility leaves two solutions there: the consistency must choose
    normals = instance_normals(pairs, options)
    for j, n in normals.items():  # the face's outward normal seen from camera j, up to sign
        assert np.degrees(np.arccos(min(1.0, abs(n @ (R[j] @ [0, 0, 1.0]))))) < 0.1
    edges = relative_rotations(pairs, normals, options)
    assert set(edges) == set(matches)
    for (i, j), (Rij, weight) in edges.items():
        assert rotation_angle_deg(Rij @ (R[j] @ R[i].T).T) < 0.1 and weight == 300


def test_the_rotation_graph_chains_groups_averages_cycles_and_drops_a_wrong_edge() -> None:
    rng = np.random.default_rng(1)
    truth = {j: random_rotation(rng) for j in range(9)}
    links = [(0, 1), (1, 2), (2, 3), (0, 3), (1, 3), (0, 2), (3, 4), (2, 4),  # group A, cycles
             (6, 7), (7, 8), (6, 8)]  # group B: shares nothing with A; 5 has no edge at all
    edges = {(i, j): (truth[j] @ truth[i].T, 10.0) for i, j in links}
    edges[(1, 3)] = (_axis_angle([0, 1, 0], 30.0) @ edges[(1, 3)][0], 10.0)  # one wrong pose
    assert components(list(range(9)), edges) == [[0, 1, 2, 3, 4], [6, 7, 8], [5]]
    (root_a, group_a), (root_b, group_b) = average_rotations(edges, min_group=3)
    assert sorted(group_a) == [0, 1, 2, 3, 4] and sorted(group_b) == [6, 7, 8]
    for root, group in ((root_a, group_a), (root_b, group_b)):
        assert np.allclose(group[root], np.eye(3))
        for j, Rj in group.items():  # the group's frame is its root's camera frame
            assert rotation_angle_deg(Rj @ (truth[j] @ truth[root].T).T) < 1e-4


def test_the_adjustment_on_the_plane_removes_rotation_errors_of_a_few_degrees() -> None:
    R, t, features, matches = _plane_world(J=6, seed=2, noise_px=0.1)
    rng = np.random.default_rng(3)
    # Start 3 degrees off (the root too, but only in tilt: its turn about the normal is the gauge).
    start = {j: _axis_angle(rng.normal(size=3), 3.0) @ R[j] for j in R}
    start[0] = R[0]
    start_t = {j: t[j] * 1.03 for j in t}
    start_t[0] = t[0]
    pairs = {e: m[::3] for e, m in matches.items()}
    R2, t2, error = adjust_on_plane(start, start_t, np.array([0, 0, 1.0]), 0, pairs, features, K)
    assert error < 0.2
    before = [rotation_angle_deg(start[j] @ R[j].T) for j in R]
    after = [rotation_angle_deg(R2[j] @ R[j].T) for j in R]
    assert min(before[1:]) > 2.9 and max(after) < 0.3, after
