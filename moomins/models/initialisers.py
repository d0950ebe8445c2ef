"""Surfel initialisers: turn a starting geometry into canonical surfels.

* ``sphere`` (radius, count): surfels on a Fibonacci sphere, tangent to it, normals outward —
  the paper's geometry initialisation for the XYZ experiments and the convergence study.
* ``points`` (a coloured point cloud, e.g. SfM's): one surfel per point, scales from the
  nearest-neighbour spacing as 3DGS/2DGS do, random orientations.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from moomins.geometry import fibonacci_sphere, matrix_to_quaternion, quaternion_to_matrix
from moomins.models.surfels import CanonicalSurfels
from moomins.registry import SURFEL_INITIALISERS


def frames_with_normal(normals: Tensor) -> Tensor:
    """(N,4) wxyz quaternions whose rotation's third column is the given unit normal."""
    n = normals / normals.norm(dim=-1, keepdim=True)
    # Any helper axis not parallel to n gives a tangent; pick the coordinate axis least aligned.
    helper = torch.zeros_like(n)
    helper[torch.arange(n.shape[0]), n.abs().argmin(dim=-1)] = 1.0
    t_u = torch.linalg.cross(helper, n, dim=-1)
    t_u = t_u / t_u.norm(dim=-1, keepdim=True)
    t_v = torch.linalg.cross(n, t_u, dim=-1)
    rot = torch.stack([t_u, t_v, n], dim=-1)
    return matrix_to_quaternion(rot)


def _inverse_sigmoid(p: float) -> float:
    return math.log(p / (1.0 - p))


def nearest_neighbour_scale(points: np.ndarray, k: int = 3) -> np.ndarray:
    """Per point sqrt(mean squared distance to its k nearest neighbours), as 3DGS sizes surfels."""
    k = min(k, len(points) - 1)
    if k < 1:
        return np.ones(len(points))
    dist, _ = cKDTree(points).query(points, k=k + 1)
    return np.sqrt(np.mean(dist[:, 1:] ** 2, axis=1)).clip(min=1e-12)


def _surfels(means: Tensor, quats: Tensor, scale: Tensor, albedo: Tensor, opacity: float,
             roughness: float) -> CanonicalSurfels:
    n = means.shape[0]
    log_scales = torch.log(scale)[:, None].expand(n, 2).clone()
    return CanonicalSurfels(
        means=means,
        quats=quats,
        log_scales=log_scales,
        opacity_logits=torch.full((n,), _inverse_sigmoid(opacity)),
        albedo=albedo,
        roughness_logits=torch.full((n, 1), _inverse_sigmoid(roughness)),
    )


@SURFEL_INITIALISERS.register("sphere")
def sphere_surfels(
    radius: float,
    count: int,
    channels: int = 3,
    albedo: float = 0.2,
    opacity: float = 0.1,
    roughness: float = 0.5,
    center: Optional[Tensor] = None,
) -> CanonicalSurfels:
    """``count`` surfels tangent to a sphere of ``radius`` (scene units), normals outward.

    Scales follow 2DGS's rule on the sphere's own points (nearest-neighbour spacing).
    Albedo 0.2 and roughness 0.5 are Spherical Voronoi's initial values; opacity 0.1 is 2DGS's.
    """
    if radius <= 0 or count < 1:
        raise ValueError(f"sphere initialiser needs radius > 0 and count >= 1, got {radius}, {count}")
    directions = fibonacci_sphere(count, phase=0.5)
    means = directions * radius + (center if center is not None else 0.0)
    scale = torch.from_numpy(nearest_neighbour_scale(means.numpy())).float()
    return _surfels(means, frames_with_normal(directions), scale,
                    torch.full((count, channels), float(albedo)), opacity, roughness)


@SURFEL_INITIALISERS.register("points")
def point_cloud_surfels(
    points: np.ndarray,
    colours: Optional[np.ndarray] = None,
    channels: int = 3,
    opacity: float = 0.1,
    roughness: float = 0.5,
    seed: int = 0,
) -> CanonicalSurfels:
    """One surfel per point (P,3) with colour (P,C) in [0,1] (or grey 0.2), random orientation."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 1:
        raise ValueError(f"points initialiser needs a (P,3) array, got shape {points.shape}")
    n = len(points)
    if colours is None:
        albedo = torch.full((n, channels), 0.2)
    else:
        albedo = torch.as_tensor(np.asarray(colours, dtype=np.float32)).reshape(n, -1)
        if albedo.shape[1] != channels:
            # A grey image with an RGB cloud (or the reverse): one explicit conversion, here.
            albedo = albedo.mean(1, keepdim=True).expand(n, channels).clone()
    generator = torch.Generator().manual_seed(seed)
    quats = torch.randn(n, 4, generator=generator)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    scale = torch.from_numpy(nearest_neighbour_scale(points)).float()
    return _surfels(torch.from_numpy(points).float(), quats, scale, albedo, opacity, roughness)


def project_albedo(
    surfels: CanonicalSurfels,
    R: Tensor,
    t: Tensor,
    K: Tensor,
    image: Tensor,
    visible_masks: Tensor,
) -> int:
    """Set each surfel's albedo to the mean photo colour where the initial poses place it.

    Not in the paper: with a sphere (or any) initial geometry and a uniform albedo, rotations
    get no photometric signal until the optimisation has painted a texture, and Adam's steps
    of ~lr per parameter make the poses drift meanwhile. Painting the texture first from the
    initial poses — surfel i of instance j lands at pixel π(R_j p_i + t_j); it counts where its
    normal faces the camera and the pixel lies in instance j's visible mask — starts the run
    with a texture that is already as sharp as the pose noise allows.

    R (J,3,3), t (J,3), K (3,3), image (H,W,C), visible_masks (J,H,W) bool. Returns how many
    surfels received a colour (the others keep theirs).
    """
    with torch.no_grad():
        a = surfels.activated()
        H, W, C = image.shape
        points = torch.einsum("jab,nb->jna", R, a.means) + t[:, None, :]  # (J,N,3)
        normals = torch.einsum("jab,nb->jna", R, quaternion_to_matrix(a.quats)[:, :, 2])
        facing = (normals * points).sum(-1) < 0
        pix = points @ K.T
        uv = pix[..., :2] / pix[..., 2:3].clamp_min(1e-9)
        u, v = uv[..., 0].round().long(), uv[..., 1].round().long()
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (points[..., 2] > 0)
        u, v = u.clamp(0, W - 1), v.clamp(0, H - 1)
        J = points.shape[0]
        in_mask = visible_masks[torch.arange(J)[:, None], v, u] & inside & facing  # (J,N)
        colours = image[v, u]  # (J,N,C)
        weight = in_mask.float()
        count = weight.sum(0)
        seen = count > 0
        mean = (colours * weight[..., None]).sum(0) / count.clamp_min(1.0)[:, None]
        albedo = surfels.params["albedo"]
        albedo[seen] = mean[seen].to(albedo.dtype)
        return int(seen.sum())
