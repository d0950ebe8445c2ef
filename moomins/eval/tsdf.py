"""Truncated signed distance fusion of depth maps and its zero level set (numpy / torch / skimage).

The volumetric fusion of Curless & Levoy (1996) as 2DGS extracts its meshes (REFERENCES.md:
depth from many views, TSDF, marching cubes, largest component), written for one bounded object:

* Voxel grid: an axis-aligned box, cubic voxels of side ``voxel``; voxel centres at
  ``origin + voxel * (i, j, k)``.
* Narrow band: only voxels within ``trunc`` (+ one voxel) of some observed surface point are
  allocated (the observed points are the depth maps back-projected; a box dilation of their
  voxels gives the band). Outside the band every view would clip the TSDF to +1 or skip the voxel,
  so nothing of the zero level set is lost; it keeps fusion cheap (Open3D's scalable volume
  allocates blocks the same way).
* Update of a voxel from one view (Open3D's rule): project the centre, take the NEAREST pixel's
  depth d (0 = no observation: skipped); sdf = d - z_voxel (along the optical axis); the voxel is
  updated only where sdf >= -trunc (not far behind the observed surface), with
  tsdf = min(1, sdf / trunc) averaged with weight 1 per view.
* Surface: marching cubes (Lewiner, ``skimage.measure.marching_cubes``) at level 0. A vertex is
  kept only if both voxels of the grid edge it lies on were observed (weight > 0); skimage's own
  ``mask`` argument does not stop cubes at the inner edge of the band from producing a false
  inner surface (never-observed voxels have no sign), so unobserved edges are removed here.
* The largest connected component (by face count) is kept (trimesh).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor


@dataclass
class TSDFVolume:
    """A dense grid whose unallocated voxels have weight 0.

    origin (3,): centre of voxel (0,0,0); voxel: side length; tsdf (X,Y,Z) float32 in [-1, 1];
    weight (X,Y,Z) float32 (number of views that updated the voxel); trunc: truncation distance.
    """

    origin: np.ndarray
    voxel: float
    trunc: float
    tsdf: np.ndarray
    weight: np.ndarray


def backproject(depth: Tensor, K: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """World points (P,3) of the pixels with depth > 0 of one view with T_c_w = (R, t).

    depth (H,W) z-depth in the camera frame; K OpenCV (pixel centre (u, v) at (u, v)).
    """
    v, u = torch.nonzero(depth > 0, as_tuple=True)
    z = depth[v, u]
    x = (u.to(z.dtype) - K[0, 2]) / K[0, 0] * z
    y = (v.to(z.dtype) - K[1, 2]) / K[1, 1] * z
    cam = torch.stack([x, y, z], dim=-1)
    return (cam - t) @ R  # R^T (x_c - t)


def band_voxels(points: np.ndarray, origin: np.ndarray, voxel: float, dims: tuple[int, int, int],
                radius_vox: int) -> np.ndarray:
    """(X,Y,Z) bool: voxels within ``radius_vox`` voxels (box) of a voxel holding a point."""
    occupied = np.zeros(dims, dtype=np.uint8)
    idx = np.rint((points - origin) / voxel).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(dims)), axis=1)
    idx = idx[inside]
    occupied[idx[:, 0], idx[:, 1], idx[:, 2]] = 1
    # A box maximum filter is separable: three 1D passes, fast even for large radii.
    return ndimage.maximum_filter(occupied, size=2 * radius_vox + 1, mode="constant") > 0


def fuse(
    depths: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    voxel: float,
    trunc: float,
) -> TSDFVolume:
    """TSDF of V depth maps (V,H,W) seen by cameras T_c_w = (R (V,3,3), t (V,3)) with intrinsics K.

    The grid covers the bounding box of the observed (back-projected) points padded by ``trunc``
    + 2 voxels, so it holds the whole band whatever the object's shape.
    """
    depths = depths.float()
    K, R, t = K.float(), R.float(), t.float()
    points = torch.cat([backproject(depths[k], K, R[k], t[k]) for k in range(depths.shape[0])]).double().numpy()
    if len(points) == 0:
        raise ValueError("TSDF fusion: no view observed any surface (all depths are 0)")
    pad = trunc + 2 * voxel
    origin = points.min(axis=0) - pad
    dims = tuple(int(d) for d in np.ceil((points.max(axis=0) + pad - origin) / voxel).astype(int) + 1)
    band = band_voxels(points, origin, voxel, dims, int(np.ceil(trunc / voxel)) + 1)
    index = np.nonzero(band)
    centres = np.stack(index, axis=1) * voxel + origin
    tsdf_sum, weight = integrate(centres, depths.numpy(), K.double().numpy(), R.double().numpy(),
                                 t.double().numpy(), trunc)
    tsdf = np.ones(dims, dtype=np.float32)
    weights = np.zeros(dims, dtype=np.float32)
    tsdf[index] = np.where(weight > 0, tsdf_sum / np.maximum(weight, 1.0), 1.0)
    weights[index] = weight
    return TSDFVolume(origin=origin, voxel=float(voxel), trunc=float(trunc), tsdf=tsdf, weight=weights)


def integrate(centres: np.ndarray, depths: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
              trunc: float, chunk: int = 1 << 15) -> tuple[np.ndarray, np.ndarray]:
    """Sum of per-view TSDF values and number of updates (P,) of voxel centres (P,3), all views.

    Plain float32 numpy on chunks of voxels (all views per chunk), so the temporaries stay in
    cache; numpy is single-threaded, which on shared cores is faster and far steadier than torch
    threads competing for them (measured: 1.3 s against 2–30 s for 600k voxels x 64 views). K is
    folded into the view matrices (h = K (R x + t): z = h_z, pixel = round(h_xy / h_z)), and each
    depth map gets a border of zeros so a voxel projecting outside the image reads "no observation".
    """
    n_views, height, width = depths.shape
    padded = np.zeros((n_views, height + 2, width + 2), dtype=np.float32)
    padded[:, 1:-1, 1:-1] = depths
    flat = padded.reshape(n_views, -1)
    P = np.einsum("ab,vbc->vac", K, R).astype(np.float32)  # (V,3,3)
    q = np.einsum("ab,vb->va", K, t).astype(np.float32)  # (V,3)
    centres = np.ascontiguousarray(centres, dtype=np.float32)
    tsdf_sum = np.zeros(len(centres), dtype=np.float32)
    weight = np.zeros(len(centres), dtype=np.float32)
    stride = width + 2
    for start in range(0, len(centres), chunk):
        x = centres[start:start + chunk]
        acc_t, acc_w = tsdf_sum[start:start + chunk], weight[start:start + chunk]
        for k in range(n_views):
            h = x @ P[k].T
            h += q[k]
            z = h[:, 2]
            inv_z = 1.0 / np.maximum(z, 1e-12)
            u = np.rint(h[:, 0] * inv_z).astype(np.int32)
            v = np.rint(h[:, 1] * inv_z).astype(np.int32)
            np.clip(u, -1, width, out=u)
            np.clip(v, -1, height, out=v)
            d = flat[k][(v + 1) * stride + (u + 1)]
            sdf = d - z
            update = (d > 0) & (sdf >= -trunc) & (z > 0)
            np.minimum(sdf / trunc, 1.0, out=sdf)
            acc_t += np.where(update, sdf, 0.0)
            acc_w += update
    return tsdf_sum, weight


def extract_surface(volume: TSDFVolume) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the zero level set over observed edges: (vertices (V,3) world, faces (F,3))."""
    from skimage.measure import marching_cubes

    tsdf, observed = volume.tsdf, volume.weight > 0
    if not (tsdf[observed] < 0).any() or not (tsdf[observed] > 0).any():
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    verts, faces, _, _ = marching_cubes(tsdf, level=0.0, allow_degenerate=False)
    # Each vertex lies on a grid edge: two coordinates are integers, the third between lo and lo+1.
    lo = np.floor(verts + 1e-6).astype(np.int64)
    hi = np.ceil(verts - 1e-6).astype(np.int64)
    limit = np.asarray(tsdf.shape) - 1
    lo, hi = np.clip(lo, 0, limit), np.clip(hi, 0, limit)
    good = observed[lo[:, 0], lo[:, 1], lo[:, 2]] & observed[hi[:, 0], hi[:, 1], hi[:, 2]]
    faces = faces[good[faces].all(axis=1)]
    used, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    return verts[used] * volume.voxel + volume.origin, faces.astype(np.int64)


def largest_component(vertices: np.ndarray, faces: np.ndarray):  # noqa: ANN201 - trimesh.Trimesh
    """The connected component with the most faces, as a ``trimesh.Trimesh``."""
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    if len(mesh.faces) == 0:
        return mesh
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return mesh
    return max(parts, key=lambda part: len(part.faces))


__all__ = ["TSDFVolume", "backproject", "band_voxels", "fuse", "integrate", "extract_surface", "largest_component"]
