"""Chamfer distance d_c between the reconstructed and the ground-truth mesh (paper Sec. 5.1).

d_c = ½ (mean over reconstructed vertices of their distance to the GT surface
       + mean over GT vertices of their distance to the reconstructed surface),
in ground-truth units, after bringing the reconstruction into the GT object frame: start
from a similarity (normally the Sim(3) of the pose alignment, ``PoseErrors.alignment``, which
maps the estimate's object frame onto the GT's) and refine it by similarity ICP.

The paper used CloudCompare V2.13.2 (ICP registration, then cloud-to-mesh distances). Ours
computes the same quantity — unsigned distance from each vertex to the exact closest point
on the other mesh's triangles, both ways — with these differences:

* registration: point-to-plane ICP with scale on exact closest surface points
  (:func:`moomins.eval.icp.icp_similarity`); CloudCompare's "fine registration" is
  point-to-point ICP (scale optional) on nearest points. Both converge to the same optimum
  for well-overlapping shapes; the paths and stopping rules differ.
* outliers: we drop the worst ``trim`` fraction (10%) of correspondences in every ICP
  iteration; CloudCompare's matching option is "final overlap" (100% by default), and the
  paper does not say which it used. The distances themselves are never trimmed.
* sampling: ICP uses at most ``max_icp_points`` vertices drawn with a fixed seed (CloudCompare
  samples 50 000 at random); d_c always uses all vertices.
* the initial pose: the paper does not say how CloudCompare's ICP was started; ours starts
  from the pose alignment when given, else from matching the meshes' area-weighted centroids
  and RMS radii. The run's evaluator (:mod:`moomins.callbacks.mesh_eval`) also tries the pose
  alignment's rotation and scale with the centroids matched (:func:`centroid_start`) and refines
  the start that places the estimate nearer the GT surface (:func:`best_start`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from moomins.eval.icp import TriangleSurface, distances_to_mesh, icp_similarity

MeshLike = trimesh.Trimesh | tuple[np.ndarray, np.ndarray]
Sim3 = tuple[float, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class ChamferResult:
    """d_c and its parts, in ground-truth units, and the registration that produced them.

    d_c: mean of the two one-sided means. est_to_gt: mean distance of the (registered)
    reconstructed vertices to the GT surface; gt_to_est: of the GT vertices to the registered
    reconstruction. sim3: (s, R (3,3), t (3,)) with x_gt = s R x_est + t, the one used.
    icp_iterations: 0 without ICP; icp_rms: RMS of the kept ICP correspondences (None
    without ICP); icp_converged: None without ICP.
    """

    d_c: float
    est_to_gt: float
    gt_to_est: float
    sim3: Sim3
    icp_iterations: int
    icp_rms: float | None
    icp_converged: bool | None


def _vertices_faces(mesh: MeshLike) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, trimesh.Trimesh):
        V, F = mesh.vertices, mesh.faces
    else:
        V, F = mesh
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"a mesh needs vertices (V,3) and faces (F,3), F > 0; got {V.shape}, {F.shape}")
    return V, F


def _moments(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, float]:
    """Area-weighted centroid and RMS radius of the surface (via triangle centroids)."""
    tri = V[F]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / 2
    c = tri.mean(axis=1)
    w = area / area.sum()
    mu = w @ c
    return mu, float(np.sqrt(w @ ((c - mu) ** 2).sum(axis=1)))


def moment_init(mesh_est: MeshLike, mesh_gt: MeshLike, with_scale: bool = True) -> Sim3:
    """A starting similarity without poses: centroids matched, RMS radii matched, no rotation."""
    (Ve, Fe), (Vg, Fg) = _vertices_faces(mesh_est), _vertices_faces(mesh_gt)
    (me, re), (mg, rg) = _moments(Ve, Fe), _moments(Vg, Fg)
    s = rg / re if with_scale and re > 0 else 1.0
    return s, np.eye(3), mg - s * me


def centroid_start(mesh_est: MeshLike, mesh_gt: MeshLike, start: Sim3) -> Sim3:
    """``start``'s scale and rotation, with the translation that matches the meshes' area-weighted
    centroids.

    Why: the pose alignment fixes the estimated object frame's origin only through the camera
    centres of the instances, each ~|t| from it, so its translation carries |t| x the rotation
    errors / sqrt(J): with 8 dice at 600 mm and 2.8 deg it was 19 mm off on a die of 37 mm (the
    pose alignment put a good mesh 10 mm from the GT, and ICP from there collapsed its scale)."""
    (Ve, Fe), (Vg, Fg) = _vertices_faces(mesh_est), _vertices_faces(mesh_gt)
    (me, _), (mg, _) = _moments(Ve, Fe), _moments(Vg, Fg)
    s, R = float(start[0]), np.asarray(start[1], float)
    return s, R, mg - s * R @ me


def placement_error(mesh_est: MeshLike, gt_surface: "TriangleSurface", start: Sim3, samples: int = 4000,
                    seed: int = 0) -> float:
    """Mean distance to the GT surface of a sample of the estimate's vertices placed by ``start``:
    which of several starts to refine (the scale is the same for all of them, so one side is enough)."""
    Ve, Fe = _vertices_faces(mesh_est)
    used = np.unique(Fe)
    if len(used) > samples:
        used = np.random.default_rng(seed).choice(used, samples, replace=False)
    s, R, t = float(start[0]), np.asarray(start[1], float), np.asarray(start[2], float)
    return float(gt_surface.closest(s * Ve[used] @ R.T + t)[0].mean())


def best_start(mesh_est: MeshLike, mesh_gt: MeshLike, starts: list[Sim3]) -> tuple[int, list[float]]:
    """The index of the start that places the estimate nearest the GT surface, and every start's error."""
    Vg, Fg = _vertices_faces(mesh_gt)
    surface = TriangleSurface(Vg, Fg)
    errors = [placement_error(mesh_est, surface, start) for start in starts]
    return int(np.argmin(errors)), errors


def chamfer_distance(
    mesh_est: MeshLike,
    mesh_gt: MeshLike,
    init_sim3: Sim3 | None = None,
    icp: bool = True,
    with_scale: bool = True,
    trim: float = 0.1,
    max_icp_points: int = 20000,
    max_icp_iter: int = 100,
    icp_tol: float = 1e-5,
    seed: int = 0,
) -> ChamferResult:
    """Chamfer distance d_c of a reconstructed mesh to the GT mesh, in GT units.

    mesh_est, mesh_gt: trimesh.Trimesh or (vertices (V,3), faces (F,3)); only vertices that
    faces use are counted. init_sim3: (s, R, t), x_gt ≈ s R x_est + t, e.g.
    ``pose_errors(...).alignment``; None: :func:`moment_init` when ``icp``, else the identity
    (the meshes are compared as given). icp: refine by similarity ICP (``with_scale=False``:
    rigid ICP; ``trim``: fraction of correspondences dropped per iteration; ICP uses at most
    ``max_icp_points`` vertices, drawn with ``seed``, for at most ``max_icp_iter`` steps, and stops
    at a step below ``icp_tol``, see below). See the module docstring for how this relates to the
    paper's CloudCompare numbers.

    Why ``icp_tol`` = 1e-5 (a step's scale, rotation and translation, the last relative to the
    source's RMS radius): once registered, the trimmed set of correspondences changes from step
    to step and the steps stop shrinking. Measured on the hexagon nut's final mesh (142k
    vertices): steps of 3.5e-2, 1.6e-3, 1.6e-4, 3.5e-5, 8.8e-6, then 3e-6 to 2e-5 for the 95
    remaining steps of 100, while d_c moved by 1e-5 relative between 10 and 100 steps; the
    former tolerance 1e-9 was never met and every evaluation ran all 100 steps. A registration
    that is still sliding (the initial sphere against the die: steps of 1e-3) runs as before.
    """
    Ve, Fe = _vertices_faces(mesh_est)
    Vg, Fg = _vertices_faces(mesh_gt)
    gt_surface = TriangleSurface(Vg, Fg)
    if init_sim3 is None:
        init_sim3 = moment_init((Ve, Fe), (Vg, Fg), with_scale) if icp else (1.0, np.eye(3), np.zeros(3))
    s, R, t = float(init_sim3[0]), np.asarray(init_sim3[1], float), np.asarray(init_sim3[2], float)
    used_e = np.unique(Fe)
    iterations, rms, converged = 0, None, None
    if icp:
        src = Ve[used_e]
        src_normals = trimesh.Trimesh(Ve, Fe, process=False).vertex_normals[used_e]
        if len(src) > max_icp_points:
            pick = np.random.default_rng(seed).choice(len(src), max_icp_points, replace=False)
            src, src_normals = src[pick], src_normals[pick]
        reverse = Vg[np.unique(Fg)]
        if len(reverse) > max_icp_points:
            reverse = reverse[np.random.default_rng(seed + 1).choice(len(reverse), max_icp_points, replace=False)]
        # The symmetric term keeps a free scale from collapsing the reconstruction onto a patch.
        res = icp_similarity(
            src, gt_surface, init=(s, R, t), with_scale=with_scale, trim=trim, max_iter=max_icp_iter, tol=icp_tol,
            reverse_points=reverse if with_scale else None, source_normals=src_normals,
        )
        s, R, t = res.scale, res.rotation, res.translation
        iterations, rms, converged = res.iterations, res.rms, res.converged
    Ve_gt = s * Ve @ R.T + t  # the reconstruction in the GT object frame
    est_to_gt = float(gt_surface.closest(Ve_gt[used_e])[0].mean())
    gt_to_est = float(distances_to_mesh(Vg[np.unique(Fg)], Ve_gt, Fe).mean())
    return ChamferResult(
        d_c=0.5 * (est_to_gt + gt_to_est),
        est_to_gt=est_to_gt,
        gt_to_est=gt_to_est,
        sim3=(s, R, t),
        icp_iterations=iterations,
        icp_rms=rms,
        icp_converged=converged,
    )
