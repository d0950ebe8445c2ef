"""Exact point–triangle distances, similarity ICP and the Chamfer distance d_c."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from moomins.eval.chamfer import chamfer_distance
from moomins.eval.icp import TriangleSurface, distances_to_mesh, icp_similarity
from moomins.geometry import random_rotations_exact_angle, rotation_angle_deg
from tests.eval.brute_force import brute_distances, closest_points_on_triangles


def _blob(subdiv: int, scale: float = 50.0, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A smooth shape without symmetries (bent, sheared ellipsoid), ~50 units across.

    seed rotates the icosphere's tessellation before the same deformation: the same surface,
    sampled by other vertices.
    """
    m = trimesh.creation.icosphere(subdiv)
    u = m.vertices if seed is None else m.vertices @ Rotation.random(random_state=seed).as_matrix().T
    v = u * [1.0, 0.7, 0.5]
    v[:, 1] += 0.3 * v[:, 0] ** 2
    v[:, 2] += 0.2 * v[:, 0] * v[:, 1]
    return v * scale, np.asarray(m.faces)


def _known_sim3() -> tuple[float, np.ndarray, np.ndarray]:
    R = random_rotations_exact_angle(1, 10.0, torch.Generator().manual_seed(1))[0].numpy()
    return 1.3, R, np.array([5.0, -3.0, 2.0])


def _to_est(V: np.ndarray, sim3: tuple) -> np.ndarray:
    """Vertices of the GT frame expressed in an estimate frame with x_gt = s R x_est + t."""
    s, R, t = sim3
    return (V - t) @ R / s


def _assert_recovers(res_sim3: tuple, true: tuple, rel: float) -> None:
    s, R, t = res_sim3
    s0, R0, t0 = true
    assert abs(s / s0 - 1) < rel
    assert rotation_angle_deg(R @ R0.T) < rel * 10.0  # relative to the 10° rotation
    assert np.linalg.norm(t - t0) < rel * np.linalg.norm(t0)


def test_point_triangle_by_hand() -> None:
    a, b, c = np.array([0.0, 0, 0]), np.array([2.0, 0, 0]), np.array([0.0, 2, 0])
    cases = [
        ([0.5, 0.5, 3.0], [0.5, 0.5, 0.0]),  # above the interior
        ([1.0, -1.0, 0.0], [1.0, 0.0, 0.0]),  # beside edge ab
        ([2.0, 2.0, 1.0], [1.0, 1.0, 0.0]),  # beyond the hypotenuse
        ([-1.0, -1.0, -1.0], [0.0, 0.0, 0.0]),  # beyond vertex a
        ([3.0, -0.5, 0.0], [2.0, 0.0, 0.0]),  # beyond vertex b
    ]
    p = np.array([q for q, _ in cases])
    exp = np.array([e for _, e in cases])
    n = len(p)
    d2, q = closest_points_on_triangles(p, np.tile(a, (n, 1)), np.tile(b, (n, 1)), np.tile(c, (n, 1)))
    assert np.allclose(q, exp, atol=1e-15) and np.allclose(d2, ((p - exp) ** 2).sum(1), atol=1e-14)
    # Degenerate triangles: collinear (a segment) and a single point.
    p = np.array([[1.0, 1.0, 0.0], [5.0, 0.0, 0.0]])
    seg = [np.tile(x, (2, 1)) for x in ([0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0])]
    d2, q = closest_points_on_triangles(p, *seg)
    assert np.allclose(q, [[1.0, 0, 0], [2.0, 0, 0]]) and np.allclose(d2, [1.0, 9.0])
    pt = [np.tile([1.0, 2.0, 3.0], (2, 1))] * 3
    d2, q = closest_points_on_triangles(p, *pt)
    assert np.allclose(q, [[1.0, 2.0, 3.0]] * 2) and np.allclose(d2, ((p - [1, 2, 3]) ** 2).sum(1))


def test_surface_query_is_exact_against_brute_force() -> None:
    V, F = _blob(2, scale=1.0)
    F = np.vstack([F, [[0, 40, 90], [3, 100, 150]]])  # a few huge triangles among small ones
    rng = np.random.default_rng(0)
    P = rng.normal(size=(400, 3)) * rng.choice([0.05, 0.5, 1.0, 5.0, 50.0], size=(400, 1))
    brute = brute_distances(P, V, F)
    surf = TriangleSurface(V, F)
    d, cp, f = surf.closest(P)
    assert np.abs(d - brute).max() < 1e-12
    assert np.allclose(np.linalg.norm(P - cp, axis=1), d, atol=1e-12)
    tri = V[F]
    d_f, _ = closest_points_on_triangles(P, *(tri[f, i] for i in range(3)))
    assert np.allclose(np.sqrt(d_f), d, atol=1e-12)  # the returned face is the one found
    # Exact to the triangle, not to sampled points: a point above a face centre.
    centre = tri[5].mean(0)
    above = centre + surf.normals[5] * 1e-3
    assert abs(surf.closest(above[None])[0][0] - 1e-3) < 1e-12


def test_far_points_on_few_long_triangles_are_exact() -> None:
    """The bushing pile's case: a tube of long thin triangles and points far from it (inside
    the bore, beyond the ends, off to the side), float64 against all triangles."""
    tube = trimesh.creation.annulus(r_min=8.0, r_max=15.0, height=20.0, sections=64)
    rng = np.random.default_rng(1)
    P = rng.normal(size=(300, 3)) * [12.0, 12.0, 25.0] + rng.choice([0.0, 30.0], size=(300, 1))
    d, _, _ = TriangleSurface(tube.vertices, tube.faces).closest(P)
    assert np.abs(d - brute_distances(P, tube.vertices, tube.faces)).max() < 1e-12


def test_distances_of_few_points_to_a_large_mesh_are_exact() -> None:
    V, F = _blob(3)
    rng = np.random.default_rng(2)
    on = V[rng.choice(len(V), 40, replace=False)] + rng.normal(scale=0.5, size=(40, 3))
    far = rng.normal(size=(20, 3)) * 80.0  # beyond the nearest-vertex bound of a fine mesh
    P = np.vstack([on, far, V[:3]])  # and points on vertices (distance 0)
    d = distances_to_mesh(P, V, F)
    assert np.abs(d - brute_distances(P, V, F)).max() < 1e-12
    assert np.all(d[-3:] == 0.0)


def test_chamfer_of_a_mesh_with_itself_is_zero() -> None:
    V, F = _blob(3)
    res = chamfer_distance((V, F), trimesh.Trimesh(V, F, process=False), icp=False)
    assert res.d_c == 0.0 and res.icp_iterations == 0 and res.icp_rms is None
    res = chamfer_distance((V, F), (V, F))  # ICP from the moment initialisation
    assert res.d_c < 1e-9 and res.icp_converged


def test_sphere_radius_r_vs_r_plus_delta() -> None:
    r, delta = 30.0, 0.5
    small = trimesh.creation.icosphere(4, radius=r)
    big = trimesh.creation.icosphere(4, radius=r + delta)
    res = chamfer_distance(small, big, icp=False)
    # Both one-sided means are δ up to the facets' tilt (cos of ~1°) and sagitta (~0.02).
    assert abs(res.est_to_gt - delta) < 0.02 * delta and abs(res.gt_to_est - delta) < 0.05 * delta
    assert abs(res.d_c - delta) < 0.03 * delta
    # Rigid ICP cannot shrink the sphere: still δ (untrimmed: trimming the farther part of
    # concentric spheres would pull them off-centre; the facets let it turn a little).
    rigid = chamfer_distance(small, big, icp=True, with_scale=False, trim=0.0, max_icp_iter=10)
    assert rigid.sim3[0] == 1.0 and np.abs(rigid.sim3[2]).max() < 1e-9
    assert abs(rigid.d_c - delta) < 0.03 * delta
    sim = chamfer_distance(small, big, icp=True)
    assert sim.d_c < 1e-6 * r and abs(sim.sim3[0] - (r + delta) / r) < 1e-9


def test_init_sim3_is_applied() -> None:
    V, F = _blob(3)
    known = _known_sim3()
    est = (_to_est(V, known), F)
    assert chamfer_distance(est, (V, F), init_sim3=known, icp=False).d_c < 1e-9
    assert chamfer_distance(est, (V, F), icp=False).d_c > 1.0  # the frames differ


def test_icp_recovers_known_similarity_same_mesh() -> None:
    V, F = _blob(3)
    known = _known_sim3()
    res = chamfer_distance((_to_est(V, known), F), (V, F))  # from the moment initialisation
    _assert_recovers(res.sim3, known, 1e-6)
    assert res.d_c < 1e-6


def test_icp_recovers_known_similarity_other_tessellation() -> None:
    Vg, Fg = _blob(5)  # 10242 vertices
    Ve, Fe = _blob(4, seed=3)  # the same surface through 2562 other vertices
    known = _known_sim3()
    res = chamfer_distance((_to_est(Ve, known), Fe), (Vg, Fg))
    _assert_recovers(res.sim3, known, 1e-3)
    assert res.icp_converged and res.d_c < 0.03  # tessellation only (shape ~50 across)


def test_icp_stops_where_trimmed_steps_stop_shrinking() -> None:
    """A noisy estimate (1 % of the size across its normals) in another tessellation: once it is
    registered, the trimmed correspondences switch from step to step and a tolerance of 1e-9 is
    never met; the default 1e-5 stops there, and d_c is that of twice the steps to 1e-4."""
    Vg, Fg = _blob(5)
    Ve, Fe = _blob(5, seed=3)
    normals = trimesh.Trimesh(Ve, Fe, process=False).vertex_normals
    Ve = Ve + normals * np.random.default_rng(0).normal(scale=0.5, size=(len(Ve), 1))
    est = (_to_est(Ve, _known_sim3()), Fe)
    default = chamfer_distance(est, (Vg, Fg), max_icp_iter=40)
    strict = chamfer_distance(est, (Vg, Fg), max_icp_iter=40, icp_tol=1e-9)
    assert not strict.icp_converged  # the case is one whose steps stop shrinking
    assert default.icp_converged and default.icp_iterations < 30
    assert abs(default.d_c / strict.d_c - 1) < 1e-4


def test_icp_with_partial_overlap_and_outliers() -> None:
    V, F = _blob(3)
    gt = TriangleSurface(V, F)
    centres = V[F].mean(axis=1)
    part = V[np.unique(F[centres[:, 0] < 0.3 * 50])]  # ~60% of the surface
    junk = trimesh.creation.icosphere(1, radius=8).vertices + [70.0, 0.0, 0.0]  # not in the GT
    src_gt = np.vstack([part, junk])
    assert 0.05 < len(junk) / len(src_gt) < 0.1
    known = _known_sim3()
    src = _to_est(src_gt, known)
    noise = random_rotations_exact_angle(1, 5.0, torch.Generator().manual_seed(2))[0].numpy()
    init = (known[0] * 1.03, noise @ known[1], known[2] + [3.0, 2.0, -2.0])
    res = icp_similarity(src, gt, init=init, trim=0.15)
    assert res.converged and res.rms < 1e-9
    _assert_recovers((res.scale, res.rotation, res.translation), known, 1e-6)
    bad = icp_similarity(src, gt, init=init, trim=0.0, max_iter=30)  # the junk pulls an untrimmed ICP away
    assert abs(bad.scale / known[0] - 1) > 1e-2
    with pytest.raises(ValueError):
        icp_similarity(src, gt, trim=1.0)


def test_symmetric_term_keeps_similarity_icp_from_collapsing() -> None:
    """A sphere against a flat box: one-way point-to-plane ICP with a free scale shrinks the
    sphere onto the box faces; matching the box's points back to the sphere prevents it."""
    import trimesh

    from moomins.eval.icp import TriangleSurface, icp_similarity

    est = trimesh.creation.icosphere(3, 1.0)
    gt = trimesh.creation.box((2.0, 2.0, 0.6))
    surface = TriangleSurface(gt.vertices, gt.faces)
    start = (1.0, np.eye(3), np.zeros(3))
    one_way = icp_similarity(est.vertices, surface, init=start, trim=0.1)
    samples = np.asarray(trimesh.sample.sample_surface(gt, 3000, seed=0)[0])
    symmetric = icp_similarity(est.vertices, surface, init=start, trim=0.1, reverse_points=samples)
    with_normals = icp_similarity(est.vertices, surface, init=start, trim=0.1, reverse_points=samples,
                                  source_normals=np.asarray(est.vertex_normals))
    assert one_way.scale < 0.6  # the failure this guards against
    assert 0.85 < symmetric.scale < 1.1 and 0.85 < with_normals.scale < 1.1


def test_a_step_that_would_flip_the_scale_is_limited(monkeypatch: pytest.MonkeyPatch) -> None:
    """A box started far off a sphere: Gauss–Newton steps ask for σ < −1 (applied as 1 + σ they
    flipped the scale's sign again and again: σ down to −7.5 and a scale of ~0 after 15 steps,
    RMS 10.8); each step's factor now stays in [1/2, 2] and the box settles inside the sphere."""
    steps: list[float] = []
    lstsq = np.linalg.lstsq

    def recording(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202 - np.linalg.lstsq's
        solution = lstsq(*args, **kwargs)
        steps.append(float(solution[0][0]))
        return solution

    monkeypatch.setattr(np.linalg, "lstsq", recording)
    gt = trimesh.creation.icosphere(2, 1.0)
    est = trimesh.creation.box((2.0, 2.0, 0.6))
    scales = []
    for max_iter in range(1, 16):
        res = icp_similarity(est.vertices, TriangleSurface(gt.vertices, gt.faces),
                             init=(0.8616, np.eye(3), np.array([1.392, -2.368, -1.323])), max_iter=max_iter,
                             reverse_points=gt.vertices, source_normals=np.asarray(est.vertex_normals))
        scales.append(res.scale)
    assert min(steps) < -1.0  # the case is the one that flipped the sign
    ratios = np.array(scales[1:]) / np.array(scales[:-1])
    assert scales[0] > 0 and np.all(ratios >= 0.5 - 1e-12) and np.all(ratios <= 2.0 + 1e-12)
    assert 0.6 < scales[-1] < 0.7 and res.rms < 0.05  # the box's corners (radius 1.45 x s) near the sphere
