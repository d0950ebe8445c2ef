"""mesh_silhouette / mesh_depth on cases whose exact pixel coverage is known."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.eval import silhouette
from moomins.eval.silhouette import mesh_depth, mesh_silhouette

SQUARE_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def _square(u0: float, u1: float, v0: float, v1: float, z: float, K: np.ndarray) -> np.ndarray:
    """Fronto-parallel square at depth z whose projection is [u0,u1] x [v0,v1] in pixels."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xs = (np.array([u0, u1]) - cx) / fx * z
    ys = (np.array([v0, v1]) - cy) / fy * z
    return np.array([[xs[0], ys[0], z], [xs[1], ys[0], z], [xs[1], ys[1], z], [xs[0], ys[1], z]])


K_STD = np.array([[300.0, 0.0, 31.5], [0.0, 280.0, 23.5], [0.0, 0.0, 1.0]])
EYE = np.eye(3)
ZERO = np.zeros(3)


def test_half_pixel_boundaries_cover_exactly_the_enclosed_centres() -> None:
    # Edges at half-integers: centres 10..19 in u and 5..12 in v are inside, nothing else.
    V = _square(9.5, 19.5, 4.5, 12.5, 200.0, K_STD)
    m = mesh_silhouette(V, SQUARE_FACES, K_STD, EYE, ZERO, 48, 64)
    expected = np.zeros((48, 64), bool)
    expected[5:13, 10:20] = True
    assert np.array_equal(m, expected)


def test_a_shift_just_under_half_a_pixel_keeps_the_coverage_and_just_over_moves_it() -> None:
    V = _square(9.5 + 0.49, 19.5 + 0.49, 4.5, 12.5, 200.0, K_STD)
    m = mesh_silhouette(V, SQUARE_FACES, K_STD, EYE, ZERO, 48, 64)
    assert np.array_equal(np.nonzero(m.any(axis=0))[0], np.arange(10, 20))
    V = _square(9.5 + 0.51, 19.5 + 0.51, 4.5, 12.5, 200.0, K_STD)
    m = mesh_silhouette(V, SQUARE_FACES, K_STD, EYE, ZERO, 48, 64)
    assert np.array_equal(np.nonzero(m.any(axis=0))[0], np.arange(11, 21))


def test_centres_exactly_on_an_edge_are_inside() -> None:
    # Identity intrinsics at z = 1 make the projection exact in floating point.
    K = np.eye(3)
    V = _square(2.0, 5.0, 1.0, 3.0, 1.0, K)
    m = mesh_silhouette(V, SQUARE_FACES, K, EYE, ZERO, 8, 8)
    expected = np.zeros((8, 8), bool)
    expected[1:4, 2:6] = True
    assert np.array_equal(m, expected)


def test_winding_pose_and_clipping_to_the_image() -> None:
    # Reversed winding, a pose that moves the square, and a square partly outside the image.
    V = _square(-10.5, 5.5, 40.5, 60.0, 100.0, K_STD) - np.array([0.0, 0.0, 50.0])
    t = np.array([0.0, 0.0, 50.0])
    m = mesh_silhouette(V, SQUARE_FACES[:, ::-1], K_STD, EYE, t, 48, 64)
    expected = np.zeros((48, 64), bool)
    expected[41:48, 0:6] = True
    assert np.array_equal(m, expected)


def test_triangles_behind_the_camera_are_ignored() -> None:
    V = _square(9.5, 19.5, 4.5, 12.5, 200.0, K_STD)
    R = np.diag([1.0, -1.0, -1.0])  # rotate the square behind the camera
    assert not mesh_silhouette(V, SQUARE_FACES, K_STD, R, ZERO, 48, 64).any()


def test_depth_of_a_tilted_plane_is_the_exact_z_at_each_centre() -> None:
    # Plane z = 100 + 0.5 x (camera frame): the z at pixel centre (u, v) solves
    # z = 100 + 0.5 (u - cx) z / fx.
    K = K_STD
    V = np.array([[-20.0, -15.0, 90.0], [20.0, -15.0, 110.0], [20.0, 15.0, 110.0], [-20.0, 15.0, 90.0]])
    d = mesh_depth(V, SQUARE_FACES, K, EYE, ZERO, 48, 64)
    m = mesh_silhouette(V, SQUARE_FACES, K, EYE, ZERO, 48, 64)
    assert np.array_equal(d > 0, m) and m.sum() > 100
    v, u = np.nonzero(m)
    z_exact = 100.0 / (1.0 - 0.5 * (u - K[0, 2]) / K[0, 0])
    assert np.allclose(d[v, u], z_exact, rtol=1e-12, atol=1e-9)


def test_depth_keeps_the_nearest_surface() -> None:
    near = _square(9.5, 19.5, 4.5, 12.5, 100.0, K_STD)
    far = _square(14.5, 29.5, 4.5, 12.5, 150.0, K_STD)
    V = np.concatenate([far, near])
    F = np.concatenate([SQUARE_FACES, SQUARE_FACES + 4])
    d = mesh_depth(V, F, K_STD, EYE, ZERO, 48, 64)
    assert np.allclose(d[8, 10:20], 100.0)
    assert np.allclose(d[8, 20:30], 150.0)
    assert d[8, 30] == 0.0 and d[8, 9] == 0.0


@pytest.mark.parametrize("n, budget", [(1, 1_500_000), (400, 1_500_000), (400, 50)])
def test_many_triangles_in_chunks_match_the_union(
    n: int, budget: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A fan of thin triangles covering a disc: the union equals the disc polygon's coverage,
    # also when a tiny budget forces one-triangle chunks.
    monkeypatch.setattr(silhouette, "_MAX_PAIRS", budget)
    ang = np.linspace(0, 2 * np.pi, n + 3)[:-1] if n > 1 else np.array([0.0, 2.0, 4.0])
    pts = np.c_[31.5 + 15 * np.cos(ang), 23.5 + 15 * np.sin(ang)]
    z = 50.0
    V = np.c_[(pts[:, 0] - 31.5) / 300 * z, (pts[:, 1] - 23.5) / 280 * z, np.full(len(pts), z)]
    V = np.vstack([[0.0, 0.0, z], V])
    F = np.array([[0, i + 1, (i + 1) % len(pts) + 1] for i in range(len(pts))])
    m = mesh_silhouette(V, F, K_STD, EYE, ZERO, 48, 64)
    vv, uu = np.mgrid[0:48, 0:64]
    # Inside the convex polygon: on the left of (or on) every edge.
    inside = np.ones((48, 64), bool)
    for i in range(len(pts)):
        a, b = pts[i], pts[(i + 1) % len(pts)]
        cross = (b[0] - a[0]) * (vv - a[1]) - (b[1] - a[1]) * (uu - a[0])
        inside &= cross >= -1e-9
    assert np.array_equal(m, inside)
