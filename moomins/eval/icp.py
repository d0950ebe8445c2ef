"""Exact closest points on a triangle mesh, and similarity ICP against it (numpy / scipy / libigl).

``TriangleSurface`` answers "closest point of the surface" exactly to the triangle (not to
sampled points), in float64, with libigl's AABB tree; ``distances_to_mesh`` answers it for a
few points on a large mesh without a tree over all of it.

``icp_similarity`` registers points to such a surface with a similarity (scale included:
SfM reconstructions have an arbitrary scale), point-to-plane, trimming the worst fraction of
correspondences every iteration for partial overlap.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import torch
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from moomins.geometry import axis_angle_to_matrix

class TriangleSurface:
    """A triangle mesh prepared for exact closest-point queries: libigl's AABB tree, float64.

    vertices (V,3) float, faces (F,3) int. Build once, query many times (ICP iterations).
    Replaced a KD-tree over triangle centroids whose search widened until no unseen triangle
    could be closer: exact too, but for points far from a mesh of a few large triangles it
    degenerated to all pairs (more than 12 minutes for one Chamfer of a bushing pile; the tree
    answers 20k such points in ~0.04 s, see benchmarks/mesh_eval.py).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"a surface needs faces of shape (F,3), F > 0, got {self.faces.shape}")
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        self.areas = norm[:, 0] / 2
        self.normals = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        self._tree = igl.AABB()
        self._tree.init(self.vertices, self.faces)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact closest surface points: points (N,3) → distance (N,), point (N,3), face id (N,)."""
        q = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        d2, face, point = self._tree.squared_distance(self.vertices, self.faces, q)
        return np.sqrt(d2), point, face


def distances_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distances (P,) of a few points (P,3) to a large mesh, without a tree over
    all of it.

    The nearest vertex bounds the distance from above (d0); the closest triangle then has all
    its vertices within d0 + L of the point (L: the longest edge; any point of a triangle lies
    within L of each of its corners), so only the triangles touching such a vertex can hold the
    closest point. For the GT vertices against a ~600k-face reconstruction this is ~3x faster
    than building the AABB tree of the whole mesh (0.8 s against 2.4 s here).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    tree = cKDTree(vertices)
    d0 = tree.query(points)[0]
    corners = vertices[faces]
    longest = float(np.sqrt(max(((corners[:, i] - corners[:, (i + 1) % 3]) ** 2).sum(axis=1).max()
                                for i in range(3))))
    near = np.zeros(len(vertices), dtype=bool)
    for ids in tree.query_ball_point(points, (d0 + longest) * (1 + 1e-12)):
        near[ids] = True
    candidates = faces[near[faces].any(axis=1)]
    d2 = igl.point_mesh_squared_distance(points, vertices, np.ascontiguousarray(candidates))[0]
    return np.sqrt(d2)


@dataclass(frozen=True)
class ICPResult:
    """Similarity x_target ≈ scale · rotation · x_source + translation, and how ICP got there.

    iterations: Gauss–Newton steps taken; rms: RMS point-to-surface distance over the kept
    (untrimmed) correspondences at the end, target units; converged: the last step was below
    the tolerance before max_iter.
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    iterations: int
    rms: float
    converged: bool


def icp_similarity(
    source: np.ndarray,
    target: TriangleSurface,
    init: tuple[float, np.ndarray, np.ndarray] | None = None,
    with_scale: bool = True,
    trim: float = 0.1,
    max_iter: int = 100,
    tol: float = 1e-9,
    reverse_points: np.ndarray | None = None,
    source_normals: np.ndarray | None = None,
) -> ICPResult:
    """Point-to-plane ICP with scale, registering source points (N,3) to a target surface.

    reverse_points: optional (P,3) points ON the target surface (e.g. its vertices). Each of
    them is then also matched to its nearest transformed source point (point-to-point), which
    makes the cost symmetric. Without it a similarity ICP can collapse: shrinking the whole
    source onto one patch of the target drives every source-to-target distance to zero. Use it
    whenever the scale is free. source_normals (N,3), the source's unit normals at its points,
    make that reverse term point-to-plane as well (exact for surfaces sampled at vertices);
    without them it is point-to-point.

    init: (s, R, t) start, x_target ≈ s R x_source + t (e.g. the Sim(3) of the pose
    alignment); None starts from the identity. with_scale=False gives rigid ICP.
    trim: fraction of correspondences with the largest point-to-surface distances dropped
    each iteration (0 keeps all; robust to parts of the source the target lacks).

    Every step linearises the residuals n_i · (x_i − q_i) (q_i the exact closest surface point
    of the current x_i, n_i its triangle's normal) in a scale step σ, a rotation vector ω and a
    translation τ about the current centroid c and RMS radius ρ (so that all 7 unknowns are
    dimensionless and comparable), x' = c + ρ ((1 + σ) exp(ω) (x − c)/ρ + τ), and solves the
    trimmed least-squares problem (minimum-norm, so a symmetry such as a sphere's rotation
    stays where it is). A step whose scale factor 1 + σ would leave [1/2, 2] is shortened along
    its direction (:func:`_limit_scale_step`), so the scale stays positive. It stops when |σ|,
    |ω| and |τ| fall below ``tol``.
    """
    src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim is the fraction of correspondences dropped, in [0, 1); got {trim}")
    # One BLAS thread: two threads fighting for two shared cores made the 18000 x 7 lstsq of
    # every step 7-10x slower (68 ms against 10 ms here), and it runs up to max_iter times.
    with threadpool_limits(limits=1, user_api="blas"):
        return _icp_loop(src, target, init, with_scale, trim, max_iter, tol, reverse_points, source_normals)


def _icp_loop(src: np.ndarray, target: TriangleSurface, init: tuple[float, np.ndarray, np.ndarray] | None,
              with_scale: bool, trim: float, max_iter: int, tol: float, reverse_points: np.ndarray | None,
              source_normals: np.ndarray | None) -> ICPResult:
    """The iterations of :func:`icp_similarity` (same arguments, checked)."""
    s, R, t = (1.0, np.eye(3), np.zeros(3)) if init is None else init
    s, R, t = float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    n_keep = max(7, int(round(len(src) * (1.0 - trim))))
    # A similarity keeps nearest neighbours: the source point nearest to a target point g under
    # (s, R, t) is the one nearest to R^T (g - t) / s, so one tree over the source serves all steps.
    source_tree = cKDTree(src) if reverse_points is not None else None
    converged, it = False, 0
    for it in range(1, max_iter + 1):
        x = s * src @ R.T + t
        dist, q, f = target.closest(x)
        keep = np.argsort(dist, kind="stable")[:n_keep]
        A, r, c, rho = _point_to_plane_rows(x[keep], q[keep], target.normals[f[keep]], with_scale)
        if reverse_points is not None:
            nearest = source_tree.query((reverse_points - t) @ R / s)[1]
            rows, rr = _reverse_rows(x[nearest], reverse_points, None if source_normals is None
                                     else source_normals[nearest], R, c, rho, with_scale)
            A = np.concatenate([A, rows])
            r = np.concatenate([r, rr])
        delta = _limit_scale_step(np.linalg.lstsq(A, -r, rcond=1e-10)[0])
        sigma, omega, tau = delta[0], delta[1:4], delta[4:]
        dR = _rotvec_to_matrix(omega)
        # x' = c + (1+σ) dR (x − c) + ρ τ applied on top of x = s R p + t.
        s, R, t = (1 + sigma) * s, dR @ R, (1 + sigma) * dR @ (t - c) + c + rho * tau
        if max(abs(sigma), np.abs(omega).max(), np.abs(tau).max()) < tol:
            converged = True
            break
    dist, _, _ = target.closest(s * src @ R.T + t)
    rms = float(np.sqrt(np.mean(np.sort(dist)[:n_keep] ** 2)))
    return ICPResult(s, R, t, it, rms, converged)


def _limit_scale_step(delta: np.ndarray) -> np.ndarray:
    """The step (σ, ω, τ), shortened along its own direction where its scale factor 1 + σ would
    leave [1/2, 2].

    Far from the target a Gauss–Newton step can ask for σ < −1: applied as it was, 1 + σ flipped
    the sign of the scale (a run logged "ICP changed the scale by x-1.22"; one test case asks for
    σ = −7). A log-scale e^σ cannot flip, but it turns the same case's later σ = 137 into a
    factor of 1e59. Limiting each step to halving or doubling keeps the scale positive and
    bounded and leaves every ordinary step (|σ| of 1e-2 and less near convergence) untouched,
    so converged results are those of the plain step.
    """
    sigma = float(delta[0])
    if sigma < -0.5:
        return delta * (-0.5 / sigma)
    if sigma > 1.0:
        return delta * (1.0 / sigma)
    return delta


def _point_to_plane_rows(x: np.ndarray, q: np.ndarray, n: np.ndarray, with_scale: bool,
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The linearised point-to-plane residuals of the kept correspondences: x (K,3) source
    points, q (K,3) their closest surface points, n (K,3) the surface normals there.

    Returns A (K,7) in (σ, ω, τ), r (K,), and the centroid c (3,) and RMS radius ρ of x that
    make the unknowns dimensionless (see :func:`icp_similarity`)."""
    c = x.mean(axis=0)
    rho = float(np.sqrt(((x - c) ** 2).sum(axis=1).mean())) or 1.0
    y = (x - c) / rho
    r = np.einsum("ij,ij->i", n, x - q) / rho
    A = np.concatenate([np.einsum("ij,ij->i", n, y)[:, None], np.cross(y, n), n], axis=1)
    if not with_scale:
        A[:, 0] = 0.0
    return A, r, c, rho


def _reverse_rows(xr: np.ndarray, reverse_points: np.ndarray, normals: np.ndarray | None,
                  R: np.ndarray, c: np.ndarray, rho: float, with_scale: bool) -> tuple[np.ndarray, np.ndarray]:
    """The reverse term's rows and residuals: each target point pulls on its nearest moved
    source point ``xr`` (P,3), point-to-plane with that point's source normal (P,3, rotated by
    R), else point-to-point (three rows a point), about the same c and ρ:
    x_k + ρ(σ y_k + ω × y_k + τ) ≈ g_k."""
    yr = (xr - c) / rho
    if normals is not None:
        nr = normals @ R.T
        rows = np.concatenate([np.einsum("ij,ij->i", nr, yr)[:, None], np.cross(yr, nr), nr], axis=1)
        rr = np.einsum("ij,ij->i", nr, xr - reverse_points) / rho
    else:
        eye = np.eye(3)
        rows = np.concatenate([
            yr[:, :, None],  # d/dσ
            np.stack([np.cross(eye[k], yr) for k in range(3)], axis=2),  # d/dω_k: e_k × y
            np.broadcast_to(eye, (len(yr), 3, 3)),  # d/dτ
        ], axis=2).reshape(-1, 7)
        rr = ((xr - reverse_points) / rho).reshape(-1)
    if not with_scale:
        rows[:, 0] = 0.0
    return rows, rr


def _rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """One rotation vector (3,) → (3,3) float64, through :func:`moomins.geometry.axis_angle_to_matrix`."""
    return axis_angle_to_matrix(torch.as_tensor(rotvec, dtype=torch.float64)).numpy()
