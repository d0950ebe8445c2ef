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
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from threadpoolctl import threadpool_limits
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


def backproject(depths: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World points (P,3) float32 of the pixels with depth > 0 of V views with T_c_w = (R_k, t_k).

    depths (V,H,W) z-depth in each camera frame; K OpenCV (pixel centre (u, v) at (u, v)).
    numpy, not torch: 64 small torch calls cost more than the fusion itself on two busy cores.
    """
    depths, K = np.asarray(depths, dtype=np.float32), np.asarray(K, dtype=np.float32)
    R, t = np.asarray(R, dtype=np.float32), np.asarray(t, dtype=np.float32)
    k, v, u = np.nonzero(depths > 0)
    z = depths[k, v, u]
    x = (u.astype(np.float32) - K[0, 2]) / K[0, 0] * z
    y = (v.astype(np.float32) - K[1, 2]) / K[1, 1] * z
    cam = np.stack([x, y, z], axis=-1) - t[k]
    return np.einsum("pi,pij->pj", cam, R[k])  # R_k^T (x_c - t_k)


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
    depths: np.ndarray | Tensor,
    K: np.ndarray | Tensor,
    R: np.ndarray | Tensor,
    t: np.ndarray | Tensor,
    voxel: float,
    trunc: float,
) -> TSDFVolume:
    """TSDF of V depth maps (V,H,W) seen by cameras T_c_w = (R (V,3,3), t (V,3)) with intrinsics K
    (numpy arrays or CPU tensors).

    The grid covers the bounding box of the observed (back-projected) points padded by ``trunc``
    + 2 voxels, so it holds the whole band whatever the object's shape.
    """
    depths = np.asarray(depths, dtype=np.float32)
    K, R, t = (np.asarray(a, dtype=np.float64) for a in (K, R, t))
    points = backproject(depths, K, R, t).astype(np.float64)
    if len(points) == 0:
        raise ValueError("TSDF fusion: no view observed any surface (all depths are 0)")
    pad = trunc + 2 * voxel
    origin = points.min(axis=0) - pad
    dims = tuple(int(d) for d in np.ceil((points.max(axis=0) + pad - origin) / voxel).astype(int) + 1)
    band = band_voxels(points, origin, voxel, dims, int(np.ceil(trunc / voxel)) + 1)
    index = np.nonzero(band)
    centres = np.stack(index, axis=1) * voxel + origin
    tsdf_sum, weight = integrate(centres, depths, K, R, t, trunc)
    tsdf = np.ones(dims, dtype=np.float32)
    weights = np.zeros(dims, dtype=np.float32)
    tsdf[index] = np.where(weight > 0, tsdf_sum / np.maximum(weight, 1.0), 1.0)
    weights[index] = weight
    return TSDFVolume(origin=origin, voxel=float(voxel), trunc=float(trunc), tsdf=tsdf, weight=weights)


def integrate(centres: np.ndarray, depths: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
              trunc: float, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Sum of per-view TSDF values and number of updates (P,) of voxel centres (P,3), all views.

    Plain float32 numpy on chunks of voxels against all views at once (arrays (chunk, V)), with
    one BLAS thread. K is folded into the view matrices (h = K (R x + t): z = h_z, pixel =
    round(h_xy / h_z)), and the depth maps get a border of zeros so a voxel projecting outside
    the image reads "no observation". The pixel's flat index is formed in float32 (exact: it
    stays below 2^24) so that one integer conversion serves both image axes.

    Why this shape (measured under load on the 2-core machine, 2.2M voxels x 64 views): the
    former loop made one (chunk, 3) x (3, 3) product per view; OpenBLAS's two threads fighting
    for the two shared cores doubled its time (57 s against 28 s with one thread), and 64 small
    calls per chunk paid Python's overhead each. Here three (chunk, 3) x (3, V) products project
    a chunk into every view, and the masking avoids ``np.where`` (several times the cost of a
    multiply by the boolean mask).
    """
    n_views, height, width = depths.shape
    padded = np.zeros((n_views, height + 2, width + 2), dtype=np.float32)
    padded[:, 1:-1, 1:-1] = depths
    flat = padded.reshape(-1)
    if flat.size >= 1 << 24:
        raise ValueError(f"TSDF fusion: {n_views} views of {height}x{width} exceed float32 pixel indices")
    P = np.einsum("ab,vbc->vac", K, R).astype(np.float32)  # (V,3,3)
    q = np.einsum("ab,vb->va", K, t).astype(np.float32)  # (V,3)
    rows = [np.ascontiguousarray(P[:, j, :].T) for j in range(3)]  # (3,V) each: h_j = x @ rows[j] + q_j
    stride = np.float32(width + 2)
    # Flat index of pixel (u, v) of view k in the padded maps: k (H+2)(W+2) + (v+1)(W+2) + (u+1).
    offset = (np.arange(n_views) * (height + 2) * (width + 2) + width + 3).astype(np.float32)
    centres = np.ascontiguousarray(centres, dtype=np.float32)
    tsdf_sum = np.zeros(len(centres), dtype=np.float32)
    weight = np.zeros(len(centres), dtype=np.float32)
    with threadpool_limits(limits=1, user_api="blas"):
        for start in range(0, len(centres), chunk):
            x = centres[start:start + chunk]
            z = x @ rows[2]
            z += q[:, 2]
            safe_z = np.maximum(z, np.float32(1e-12))
            index = _pixel(x @ rows[1], q[:, 1], safe_z, height)
            index *= stride
            index += _pixel(x @ rows[0], q[:, 0], safe_z, width)
            index += offset
            d = np.take(flat, index.astype(np.int64))
            sdf = d - z
            update = (d > 0) & (sdf >= -trunc) & (z > 0)
            sdf /= np.float32(trunc)
            np.minimum(sdf, np.float32(1.0), out=sdf)
            sdf *= update
            tsdf_sum[start:start + chunk] = sdf.sum(axis=1)
            weight[start:start + chunk] = np.count_nonzero(update, axis=1)
    return tsdf_sum, weight


def _pixel(h: np.ndarray, offset: np.ndarray, z: np.ndarray, size: int) -> np.ndarray:
    """Nearest pixel coordinate (chunk, V) along one image axis, float32, clipped to [-1, size]."""
    h += offset
    h /= z
    np.rint(h, out=h)
    return np.clip(h, -1, size, out=h)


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
    """The connected component with the most faces, as a ``trimesh.Trimesh`` (small holes filled).

    What ``max(mesh.split(only_watertight=False), key=face count)`` gives (the first of equal
    size; trimesh's submesh with its hole repair), but with the components labelled by one
    sparse-graph pass and only the largest one built: ``split`` built a mesh and repaired the
    holes of each of the ~900 scraps a real reconstruction leaves (13 s against ~1.5 s for 600k
    faces under load).
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    if len(mesh.faces) == 0:
        return mesh
    labels = face_components(mesh.faces)
    sizes = np.bincount(labels)
    if len(sizes) <= 1:
        return mesh
    # scipy numbers the components in the order of their first face, as split orders its parts.
    keep = np.flatnonzero(labels == int(np.argmax(sizes)))
    return mesh.submesh([keep], only_watertight=False, repair=True)[0]


def face_components(faces: np.ndarray) -> np.ndarray:
    """(F,) component label of each face; faces are adjacent across an edge used by exactly two."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key = edges[:, 0] * (int(faces.max()) + 1) + edges[:, 1]
    order = np.argsort(key, kind="stable")
    key = key[order]
    # Runs of equal keys: an edge shared by exactly two faces is a run of length two.
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    lengths = np.diff(np.r_[starts, len(key)])
    pairs = order[starts[lengths == 2, None] + np.arange(2)] // 3
    n = len(faces)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


__all__ = ["TSDFVolume", "backproject", "band_voxels", "fuse", "integrate", "extract_surface", "largest_component",
           "face_components"]
