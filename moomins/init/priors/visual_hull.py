"""A visual hull of the canonical object from the instances' masks and (approximate) poses.

Not in the paper, which starts the XYZ experiments from a sphere. On objects a few tens of
pixels across, a sphere is far enough from the true shape that the joint optimisation finds
lower-loss solutions with wrong poses (the geometry and the poses trade off), while the same
optimisation started from the right geometry converges. Every instance's amodal mask is a
silhouette of the SAME object seen from a different direction (its pose), so carving a voxel
grid of the object frame by all of them gives the object's visual hull — the exact shape for a
convex object. Pose errors make silhouettes disagree, so a voxel is kept where a large
fraction of the instances (not all) see it inside their masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy import ndimage
from skimage import measure
from torch import Tensor


@dataclass
class Hull:
    """The carved shape: a mesh in the object frame and the carving's statistics."""

    mesh: trimesh.Trimesh
    voxel_size: float
    kept_fraction: float  # of the grid's voxels
    views: int


def carve_visual_hull(
    R: Tensor,
    t: Tensor,
    K: Tensor,
    masks: Tensor,
    center: Tensor,
    half_extent: float,
    resolution: int = 64,
    min_fraction: float = 0.85,
    dilate_px: int = 1,
) -> Hull:
    """Carve the object-frame cube centre ± half_extent by J silhouettes.

    R (J,3,3), t (J,3): T_c_o of the instances; K (3,3); masks (J,H,W) bool amodal masks;
    resolution: voxels per side. A voxel survives where at least ``min_fraction`` of the views
    whose image contains it project it inside their (``dilate_px``-dilated) mask. Raises
    ValueError when nothing survives (masks and poses do not agree at all).
    """
    J, H, W = masks.shape
    axis = torch.linspace(-half_extent, half_extent, resolution, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(-1, 3)
    grid = grid + center.double()
    m = masks.numpy().astype(bool)
    if dilate_px > 0:
        # Pixel-centre sampling and the pose noise both shrink a hull; a pixel of slack undoes it.
        m = np.stack([ndimage.binary_dilation(mask, iterations=dilate_px) for mask in m])
    inside = torch.zeros(grid.shape[0], dtype=torch.int32)
    seen = torch.zeros(grid.shape[0], dtype=torch.int32)
    masks_t = torch.from_numpy(m)
    Kd = K.double()
    for j in range(J):
        cam = grid @ R[j].double().T + t[j].double()
        pix = cam @ Kd.T
        u = torch.round(pix[:, 0] / pix[:, 2]).long()
        v = torch.round(pix[:, 1] / pix[:, 2]).long()
        in_image = (cam[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        hit = torch.zeros_like(in_image)
        hit[in_image] = masks_t[j, v[in_image], u[in_image]]
        seen += in_image.int()
        inside += hit.int()
    occupied = (seen > 0) & (inside.float() >= min_fraction * seen.float())
    volume = occupied.reshape(resolution, resolution, resolution).numpy()
    if not volume.any():
        raise ValueError("visual hull is empty: the masks and poses do not agree")
    # Keep the largest connected blob; stray voxels near silhouettes are noise.
    labels, count = ndimage.label(volume)
    if count > 1:
        sizes = ndimage.sum(volume, labels, index=np.arange(1, count + 1))
        volume = labels == (1 + int(np.argmax(sizes)))
    # A smoothed occupancy gives marching cubes a surface between voxel centres, not stairs.
    field = ndimage.gaussian_filter(volume.astype(np.float32), sigma=0.8)
    field = np.pad(field, 1)
    step = 2.0 * half_extent / (resolution - 1)
    verts, faces, _, _ = measure.marching_cubes(field, level=0.5, spacing=(step, step, step))
    verts = verts - step + (center.double().numpy() - half_extent)
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if mesh.volume < 0:
        # marching cubes on an occupancy (1 inside) winds the faces inwards; the surfels take
        # their normals from the faces, and the albedo painter needs them to point outwards.
        mesh.invert()
    return Hull(mesh=mesh, voxel_size=step, kept_fraction=float(volume.mean()), views=J)


def surfels_on_mesh(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points spread evenly over the surface (P,3) and their outward unit normals (P,3)."""
    points, faces = trimesh.sample.sample_surface_even(mesh, count, seed=seed)
    if len(points) < count // 2:  # the even sampler rejects too much on tiny meshes
        points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    normals = mesh.face_normals[faces]
    return np.asarray(points), np.asarray(normals)
