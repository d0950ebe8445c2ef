"""Benchmark scenes: J instances of one canonical object of N surfels, seen by one camera.

The canonical object is a sphere of radius 1 covered by N surfels tangent to it (a Fibonacci
lattice), each with scale ~ the mean nearest-neighbour spacing, as the surfels of a reconstructed
object are. Instances sit on a grid over the image (no overlap), each at its own random rotation,
at the depth that makes the sphere ``diameter_px`` pixels wide (default: as large as the grid cell
allows, at most 70 px). Everything is in the camera frame: ``scene.inputs`` is the
:class:`~moomins.rasterizers.RasterInputs` of one ``rasterize(...)`` call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import torch
from torch import Tensor

from moomins.geometry import matrix_to_quaternion
from moomins.rasterizers import RasterInputs


@dataclass(frozen=True)
class BenchScene:
    """A benchmark scene: the rasterizer's inputs and how the scene was made (for the tables)."""

    inputs: RasterInputs
    n_instances: int
    n_surfels: int
    diameter_px: float

    def label(self) -> str:
        return f"{self.n_instances}x{self.n_surfels} @ {self.inputs.width}x{self.inputs.height}"

    def to(self, device: str) -> "BenchScene":
        return replace(self, inputs=self.inputs.to(device=device))


def grid_shape(n: int, width: int, height: int) -> tuple[int, int]:
    """(columns, rows) with columns * rows >= n that maximises the smaller cell side."""
    best = (n, 1)
    best_side = 0.0
    for cols in range(1, n + 1):
        rows = -(-n // cols)
        side = min(width / cols, height / rows)
        if side > best_side:
            best, best_side = (cols, rows), side
    return best


def fibonacci_sphere(n: int) -> Tensor:
    """(n,3) nearly uniform unit vectors."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1.0 - 2.0 * i / n)
    theta = math.pi * (1.0 + 5.0 ** 0.5) * i
    return torch.stack([torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], -1)


def random_rotations(n: int, g: torch.Generator) -> Tensor:
    """(n,3,3) uniformly random rotations (QR of Gaussian matrices, sign-fixed)."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    det = torch.linalg.det(q)
    q[:, :, 2] *= det[:, None]
    return q


def canonical_sphere(n: int, g: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """Surfels tangent to the unit sphere: positions (n,3), frames (n,3,3) [t_u, t_v, normal]
    as columns, scales (n,2) ~ the mean nearest-neighbour spacing (with mild anisotropy)."""
    points = fibonacci_sphere(n)
    dist = torch.cdist(points, points)
    dist.fill_diagonal_(float("inf"))
    spacing = float(dist.min(1).values.mean())
    helper = torch.randn(n, 3, generator=g, dtype=torch.float64)
    t_u = torch.linalg.cross(points, helper, dim=-1)
    t_u = t_u / t_u.norm(dim=-1, keepdim=True)
    t_v = torch.linalg.cross(points, t_u, dim=-1)
    frames = torch.stack([t_u, t_v, points], -1)
    scales = spacing * (0.8 + 0.4 * torch.rand(n, 2, generator=g, dtype=torch.float64))
    return points, frames, scales


def instance_scene(n_instances: int, n_surfels: int, width: int, height: int, seed: int = 0,
                   diameter_px: Optional[float] = None, channels: int = 4,
                   dtype: torch.dtype = torch.float32) -> BenchScene:
    """J = n_instances copies of an N = n_surfels sphere, spread over a width x height image."""
    g = torch.Generator().manual_seed(seed)
    focal = 0.9 * width
    K = torch.tensor([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    cols, rows = grid_shape(n_instances, width, height)
    cell_w, cell_h = width / cols, height / rows
    if diameter_px is None:
        diameter_px = min(70.0, 0.9 * min(cell_w, cell_h))
    points, frames, scales = canonical_sphere(n_surfels, g)
    cells = torch.randperm(cols * rows, generator=g)[:n_instances]
    u = (cells % cols).to(torch.float64) * cell_w + cell_w / 2 + (torch.rand(n_instances, generator=g) - 0.5) * 0.05 * cell_w
    v = (cells // cols).to(torch.float64) * cell_h + cell_h / 2 + (torch.rand(n_instances, generator=g) - 0.5) * 0.05 * cell_h
    depth = (2.0 * focal / diameter_px) * (1.0 + 0.05 * (torch.rand(n_instances, generator=g, dtype=torch.float64) - 0.5))
    centres = torch.stack([(u - K[0, 2]) / focal * depth, (v - K[1, 2]) / focal * depth, depth], -1)
    rot = random_rotations(n_instances, g)
    means = (torch.einsum("jab,nb->jna", rot, points) + centres[:, None, :]).reshape(-1, 3)
    world_frames = torch.einsum("jab,nbc->jnac", rot, frames).reshape(-1, 3, 3)
    m = n_instances * n_surfels
    if not m:
        return None  # type: ignore[return-value]
    inputs = RasterInputs(
        means=means.to(dtype),
        quats=matrix_to_quaternion(world_frames).to(dtype),
        scales=scales.repeat(n_instances, 1).to(dtype),
        opacities=(0.6 + 0.4 * torch.rand(n_surfels, generator=g, dtype=torch.float64)).repeat(n_instances).to(dtype),
        features=torch.rand(n_surfels, channels, generator=g, dtype=torch.float64).repeat(n_instances, 1).to(dtype),
        K=K.to(dtype), width=width, height=height,
        background=torch.full((channels,), 0.5, dtype=dtype),
    )
    return BenchScene(inputs, n_instances=n_instances, n_surfels=n_surfels, diameter_px=float(diameter_px))


__all__ = ["BenchScene", "instance_scene", "grid_shape", "canonical_sphere", "fibonacci_sphere"]
