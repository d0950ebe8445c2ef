"""Mesh extraction: TSDF of exact depth maps, and surfels sampled on a sphere and a cube give
d_c <= 2 % of the radius against the true surface."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from moomins.eval.mesh import MeshOptions, extract_mesh, fibonacci_sphere, virtual_cameras, write_mesh
from moomins.eval.tsdf import extract_surface, fuse, integrate, largest_component
from moomins.geometry import matrix_to_quaternion
from tests.eval.brute_force import brute_integrate

# Coarser than the defaults (R/100, 256 px, 64 views) to keep the test fast; still >= 60 views.
FAST = MeshOptions(n_views=60, resolution=128, voxels_per_radius=50)


@pytest.fixture(autouse=True)
def _one_thread():
    # Rendering 60 views is many small torch passes; on two shared, busy cores one thread is
    # several times faster (and steadier) than two fighting for them.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _tangent_quats(normals: np.ndarray) -> torch.Tensor:
    helper = np.where(np.abs(normals[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t_u = np.cross(normals, helper)
    t_u /= np.linalg.norm(t_u, axis=1, keepdims=True)
    t_v = np.cross(normals, t_u)
    return matrix_to_quaternion(torch.from_numpy(np.stack([t_u, t_v, normals], axis=-1))).float()


def sphere_surfels(radius: float, n: int) -> tuple[torch.Tensor, ...]:
    normals = fibonacci_sphere(n)
    spacing = math.sqrt(4 * math.pi / n) * radius
    return (torch.from_numpy(normals * radius).float(), _tangent_quats(normals),
            torch.full((n, 2), 0.7 * spacing), torch.full((n,), 0.9))


def cube_surfels(half: float, per_side: int) -> tuple[torch.Tensor, ...]:
    """A per_side x per_side grid of tangent surfels on each face of the cube [-half, half]^3."""
    spacing = 2 * half / per_side
    g = (np.arange(per_side) + 0.5) * spacing - half
    a, b = [x.ravel() for x in np.meshgrid(g, g, indexing="ij")]
    means, normals = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((a.size, 3))
            others = [k for k in range(3) if k != axis]
            p[:, others[0]], p[:, others[1]], p[:, axis] = a, b, sign * half
            n = np.zeros((a.size, 3))
            n[:, axis] = sign
            means.append(p)
            normals.append(n)
    means, normals = np.concatenate(means), np.concatenate(normals)
    m = len(means)
    return (torch.from_numpy(means).float(), _tangent_quats(normals), torch.full((m, 2), 0.7 * spacing),
            torch.full((m,), 0.9))


def distance_to_cube(points: np.ndarray, half: float) -> np.ndarray:
    """Exact unsigned distance of points to the surface of the cube [-half, half]^3."""
    q = np.abs(points) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return np.abs(outside + inside)


def sample_cube(half: float, n: int, rng: np.random.Generator) -> np.ndarray:
    p = rng.uniform(-half, half, size=(n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -half, half)
    return p


def gt_to_est(gt_points: np.ndarray, mesh) -> np.ndarray:  # noqa: ANN001
    """Distance of true-surface points to the mesh, via a dense even sampling of the mesh
    (sample spacing ~ radius / 300: an upper bound within that of the exact distance)."""
    import trimesh

    samples, _ = trimesh.sample.sample_surface_even(mesh, 200_000, seed=0)
    return cKDTree(np.vstack([samples, mesh.vertices])).query(gt_points)[0]


def sphere_depths(radius: float, options: MeshOptions) -> tuple[np.ndarray, ...]:
    """(K, R, t, depths (V,H,W)) of exact z-depth maps of a sphere at the origin."""
    K, R, t = virtual_cameras(np.zeros(3), 1.1 * radius, options)
    size = options.resolution
    v, u = np.mgrid[0:size, 0:size].astype(float)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    depths = []
    for k in range(len(R)):  # z-depth of the first hit of each pixel ray with the sphere
        centre = -R[k].T @ t[k]
        d = rays @ R[k]
        a, b, c = (d * d).sum(-1), 2 * d @ centre, centre @ centre - radius**2
        disc = b * b - 4 * a * c
        depths.append(np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0))
    return K, R, t, np.stack(depths)


def test_tsdf_of_exact_depth_maps_recovers_a_sphere() -> None:
    radius = 2.0
    K, R, t, depths = sphere_depths(radius, MeshOptions(n_views=60, resolution=96))
    voxel = radius / 40
    volume = fuse(torch.tensor(depths), torch.tensor(K), torch.tensor(R), torch.tensor(t), voxel, 5 * voxel)
    mesh = largest_component(*extract_surface(volume))
    error = np.abs(np.linalg.norm(mesh.vertices, axis=1) - radius)
    assert error.mean() < 0.003 * radius and error.max() < 0.02 * radius
    assert mesh.is_watertight
    # Outward orientation and the right volume (no inner surface at the edge of the band).
    assert abs(mesh.volume - 4 / 3 * math.pi * radius**3) < 0.02 * 4 / 3 * math.pi * radius**3


def test_fusion_follows_the_rule_voxel_by_voxel() -> None:
    """The vectorised float32 fusion against the rule applied voxel by voxel, view by view, in
    float64, on voxels in and around a sphere (in front, in the band, behind, outside every view).
    Float32 rounding may move a projection that falls within ~1e-6 px of a pixel border to the
    other pixel: at most a few voxel-views of the ~10^5 differ."""
    radius = 1.0
    K, R, t, depths = sphere_depths(radius, MeshOptions(n_views=12, resolution=48))
    rng = np.random.default_rng(0)
    centres = rng.uniform(-1.6, 1.6, size=(3000, 3))
    fast_sum, fast_weight = integrate(centres, depths.astype(np.float32), K, R, t, trunc=0.15)
    ref_sum, ref_weight = brute_integrate(centres, depths.astype(np.float32), K, R, t, trunc=0.15)
    assert 0.2 < (ref_weight > 0).mean() < 0.95  # observed and unobserved voxels both occur
    same = fast_weight == ref_weight
    assert same.mean() > 0.998
    assert np.abs(fast_sum[same] - ref_sum[same]).max() < 1e-4


def test_largest_component_is_that_of_trimesh_split() -> None:
    """Three spheres of different sizes, the largest with a one-triangle hole (split's repair
    fills it): the same vertices, in the same order, and the same faces as split's largest part."""
    import trimesh

    big = trimesh.creation.icosphere(3, 1.0)
    big = trimesh.Trimesh(big.vertices, big.faces[1:], process=False)  # a hole
    parts = [trimesh.creation.icosphere(1, 0.2).apply_translation([3.0, 0, 0]), big,
             trimesh.creation.icosphere(2, 0.3).apply_translation([0, 3.0, 0])]
    merged = trimesh.util.concatenate(parts)
    mesh = largest_component(merged.vertices, merged.faces)
    reference = max(trimesh.Trimesh(merged.vertices, merged.faces, process=True).split(only_watertight=False),
                    key=lambda part: len(part.faces))
    assert len(mesh.faces) == len(big.faces) + 1 and mesh.is_watertight
    assert np.array_equal(mesh.vertices, reference.vertices)
    rows = [faces[np.lexsort(faces.T[::-1])] for faces in (mesh.faces, reference.faces)]
    assert np.array_equal(rows[0], rows[1])


def _check(mesh, radius: float, est_to_gt: np.ndarray, back: np.ndarray, gt_mesh) -> None:  # noqa: ANN001
    """Both one-sided means and d_c <= 2 % of the radius; the same with moomins.eval.chamfer
    (no ICP: the frames are the same) where that module exists."""
    assert len(mesh.faces) > 1000 and len(mesh.split(only_watertight=False)) == 1
    assert est_to_gt.mean() <= 0.02 * radius, est_to_gt.mean() / radius
    assert back.mean() <= 0.02 * radius, back.mean() / radius
    assert 0.5 * (est_to_gt.mean() + back.mean()) <= 0.02 * radius
    try:
        from moomins.eval.chamfer import chamfer_distance
    except ImportError:
        return
    result = chamfer_distance(mesh, gt_mesh, icp=False)
    assert result.d_c <= 0.02 * radius, result.d_c / radius
    assert abs(result.est_to_gt - est_to_gt.mean()) < 1e-3 * radius  # the exact distances agree


def test_surfels_on_a_sphere_give_its_mesh_within_two_percent(tmp_path) -> None:  # noqa: ANN001
    radius = 3.0
    result = extract_mesh(*sphere_surfels(radius, 1500), rasterizer="auto", options=FAST)
    mesh = result.mesh
    est_to_gt = np.abs(np.linalg.norm(mesh.vertices, axis=1) - radius)
    back = gt_to_est(fibonacci_sphere(5000) * radius, mesh)
    import trimesh

    _check(mesh, radius, est_to_gt, back, trimesh.creation.icosphere(subdivisions=5, radius=radius))
    assert abs(result.radius - radius) < 1e-4 and abs(result.voxel - radius / 50) < 1e-6
    path = write_mesh(mesh, tmp_path / "mesh.ply")
    assert len(trimesh.load(path).vertices) == len(mesh.vertices)


def test_surfels_on_a_cube_give_its_mesh_within_two_percent() -> None:
    half = 1.0
    result = extract_mesh(*cube_surfels(half, 16), rasterizer="auto", options=FAST)
    mesh = result.mesh
    est_to_gt = distance_to_cube(mesh.vertices, half)
    back = gt_to_est(sample_cube(half, 5000, np.random.default_rng(0)), mesh)
    # 2 % of the half side (the cube's circumradius is sqrt(3) larger: stricter than required).
    import trimesh

    box = trimesh.creation.box(extents=(2 * half,) * 3)
    vertices, faces = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=0.05 * half)
    _check(mesh, half, est_to_gt, back, trimesh.Trimesh(vertices, faces))


def test_surfels_too_transparent_to_reach_alpha_one_half_give_an_empty_mesh() -> None:
    means, quats, scales, _ = sphere_surfels(1.0, 300)
    result = extract_mesh(means, quats, scales, torch.full((300,), 0.01), rasterizer="auto",
                          options=MeshOptions(n_views=60, resolution=32))
    assert len(result.mesh.faces) == 0
