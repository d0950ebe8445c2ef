"""Mesh of the canonical object from its surfels: depth from many views, TSDF, marching cubes.

The standard 2DGS extraction (REFERENCES.md; the paper's Sec. 5.1 follows it), for the canonical
object alone, in its own frame and units:

1. Views: ``n_views`` (>= 60) virtual cameras on a Fibonacci sphere around the centroid of the
   surfel centres, each looking at it, at distance ``distance_factor`` x R_b (R_b = ``radius`` x
   ``margin``, radius = the largest centre distance from the centroid unless given), with a focal
   length that fits the bounding sphere R_b into the image (``fill`` of the half-width).
2. Render: the canonical surfels placed by the view's T_c_o, rasterised by a moomins backend with
   the camera at the identity (the same contract training uses). Depth: the MEDIAN ray-splat
   intersection depth by default (``depth="median"``, 2DGS's choice for bounded objects: it is the
   depth of one real surfel, while the alpha-normalised expected depth averages the front and back
   layers where they blend at silhouettes and grazing angles, which puts a skirt of false surface
   around every occluding contour); ``depth="expected"`` is available. Depth is zeroed where the
   accumulated alpha < ``alpha_threshold`` (0.5).
3. TSDF fusion (``moomins.eval.tsdf``) with voxel = radius / ``voxels_per_radius`` and truncation
   = ``trunc_voxels`` voxels, marching cubes, the largest connected component.

All lengths are relative to the object's radius, so the result does not depend on the units.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np
import torch
from torch import Tensor

from moomins.eval.tsdf import extract_surface, fuse, largest_component
from moomins.geometry import fibonacci_sphere as sphere_directions
from moomins.geometry import matrix_to_quaternion, quaternion_multiply

log = logging.getLogger("moomins")


@dataclass
class MeshOptions:
    """``callbacks.mesh_eval.mesh`` (all lengths relative to the object radius)."""

    n_views: int = 64
    resolution: int = 256
    depth: str = "median"  # median | expected
    alpha_threshold: float = 0.5
    voxels_per_radius: float = 100.0
    trunc_voxels: float = 5.0
    distance_factor: float = 3.0  # camera distance / R_b
    margin: float = 1.1  # R_b = radius x margin (surfels reach beyond their centres)
    fill: float = 0.95  # fraction of the half image the bounding sphere spans
    keep_largest: bool = True


@dataclass
class MeshResult:
    """The mesh (``trimesh.Trimesh``, object frame, scene units) and how it was made."""

    mesh: Any
    centre: np.ndarray
    radius: float
    voxel: float
    seconds: dict[str, float] = field(default_factory=dict)


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n,3) unit vectors spread evenly over the sphere (the sphere initialiser's spiral), numpy."""
    return sphere_directions(n, phase=0.5, dtype=torch.float64).numpy()


def look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_c_o = (R, t) of an OpenCV camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera axes in object coordinates
    return R, -R @ eye


def virtual_cameras(centre: np.ndarray, radius_b: float,
                    options: MeshOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K (3,3), R (V,3,3), t (V,3)) of the virtual views (see the module docstring)."""
    distance = options.distance_factor * radius_b
    half_angle = math.asin(min(radius_b / distance, 0.999))
    size = options.resolution
    focal = options.fill * (size / 2.0) / math.tan(half_angle)
    K = np.array([[focal, 0.0, (size - 1) / 2.0], [0.0, focal, (size - 1) / 2.0], [0.0, 0.0, 1.0]])
    Rs, ts = [], []
    for direction in fibonacci_sphere(options.n_views):
        R, t = look_at(centre + distance * direction, centre)
        Rs.append(R)
        ts.append(t)
    return K, np.stack(Rs), np.stack(ts)


def render_depths(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    rasterize: Callable[..., Any],
    resolution: int,
    near: float,
    far: float,
    depth: str = "median",
    alpha_threshold: float = 0.5,
) -> Tensor:
    """(V,H,W) depth maps of object-frame surfels seen from views T_c_o = (R_k, t_k), 0 where
    alpha < ``alpha_threshold``."""
    if depth not in ("median", "expected"):
        raise ValueError(f"mesh depth must be 'median' or 'expected', got {depth!r}")
    device = means.device
    Kt = torch.as_tensor(K, dtype=torch.float32, device=device)
    features = torch.ones(means.shape[0], 1, device=device)
    maps = []
    with torch.no_grad():
        for k in range(R.shape[0]):
            Rk = torch.as_tensor(R[k], dtype=torch.float32, device=device)
            tk = torch.as_tensor(t[k], dtype=torch.float32, device=device)
            q = quaternion_multiply(matrix_to_quaternion(Rk)[None].expand_as(quats), quats)
            out = rasterize(means @ Rk.T + tk, q, scales, opacities, features, Kt, resolution, resolution,
                            background=None, near=near, far=far)
            d = (out.median_depth if depth == "median" else out.depth)[..., 0]
            maps.append(torch.where(out.alpha[..., 0] >= alpha_threshold, d, torch.zeros_like(d)).cpu())
    return torch.stack(maps)


def extract_mesh(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    rasterizer: Union[str, Callable[..., Any]] = "auto",
    options: Optional[MeshOptions] = None,
    radius: Optional[float] = None,
) -> MeshResult:
    """The canonical object's mesh from its ACTIVATED surfels (object frame): means (N,3),
    quats (N,4) wxyz, scales (N,2) linear, opacities (N,) in [0,1]. ``rasterizer``: a backend
    name (``moomins.rasterizers.get_rasterizer``) or a function with the rasterizer contract."""
    options = options or MeshOptions()
    if options.n_views < 1:
        raise ValueError("mesh extraction needs at least one view")
    if isinstance(rasterizer, str):
        from moomins.rasterizers import get_rasterizer

        rasterizer = get_rasterizer(rasterizer)
    seconds: dict[str, float] = {}
    means, quats = means.detach().float(), quats.detach().float()
    scales, opacities = scales.detach().float(), opacities.detach().float()
    points = means.cpu().double().numpy()
    centre = points.mean(axis=0)
    if radius is None:
        radius = float(np.linalg.norm(points - centre, axis=1).max())
    radius = max(float(radius), 1e-12)
    radius_b = options.margin * radius
    K, R, t = virtual_cameras(centre, radius_b, options)
    distance = options.distance_factor * radius_b

    started = time.perf_counter()
    depths = render_depths(means, quats, scales, opacities, K, R, t, rasterizer, options.resolution,
                           near=max(distance - 2.0 * radius_b, 1e-3 * distance), far=distance + 4.0 * radius_b,
                           depth=options.depth, alpha_threshold=options.alpha_threshold)
    seconds["render"] = time.perf_counter() - started

    voxel = radius / options.voxels_per_radius
    if not bool((depths > 0).any()):
        # Nothing reaches alpha >= alpha_threshold from any view (e.g. right after an opacity
        # reset): there is no surface to extract. An empty mesh, not an error: a run goes on.
        import trimesh

        log.warning("mesh extraction: no view has alpha >= %.2f anywhere; the mesh is empty", options.alpha_threshold)
        return MeshResult(mesh=trimesh.Trimesh(), centre=centre, radius=radius, voxel=voxel, seconds=seconds)
    started = time.perf_counter()
    volume = fuse(depths, torch.as_tensor(K), torch.as_tensor(R), torch.as_tensor(t),
                  voxel, options.trunc_voxels * voxel)
    seconds["fuse"] = time.perf_counter() - started

    started = time.perf_counter()
    vertices, faces = extract_surface(volume)
    if options.keep_largest:
        mesh = largest_component(vertices, faces)
    else:
        import trimesh

        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    seconds["marching_cubes"] = time.perf_counter() - started
    return MeshResult(mesh=mesh, centre=centre, radius=radius, voxel=voxel, seconds=seconds)


def write_mesh(mesh: Any, path: Union[str, Path]) -> Path:
    """Write a ``trimesh.Trimesh`` as PLY (binary), creating the directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path), file_type="ply")
    return path


__all__ = ["MeshOptions", "MeshResult", "fibonacci_sphere", "look_at", "virtual_cameras", "render_depths",
           "extract_mesh", "write_mesh"]
