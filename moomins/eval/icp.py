"""Exact closest points on a triangle mesh, and similarity ICP against it (numpy / scipy).

``TriangleSurface`` answers "closest point of the surface" exactly to the triangle (not to
sampled points): a KD-tree over triangle centroids proposes the k nearest triangles, their
exact point–triangle distances give an upper bound d, and the search widens (k doubles)
until the k-th centroid is farther than d + r, r the largest centroid-to-vertex radius, so
that no unseen triangle can be closer. Triangles are grouped by radius into power-of-two
buckets (one tree each) so that a few huge triangles do not widen the search for all others.

``icp_similarity`` registers points to such a surface with a similarity (scale included:
SfM reconstructions have an arbitrary scale), point-to-plane, trimming the worst fraction of
correspondences every iteration for partial overlap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from moomins.geometry import axis_angle_to_matrix

_MAX_PAIRS = 1 << 17  # point–triangle pairs per vectorised batch (~60 MB of temporaries)


def closest_points_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of triangle (a, b, c) to p, pairwise: all (M,3) → (squared distance (M,), point (M,3)).

    The closest point is the orthogonal projection when it falls inside the triangle, else
    the closest point of one of the three edges; degenerate triangles (zero area, or a point)
    fall back to their edges, which is exact for them too.
    """
    e0, e1, w = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", e0, e0)
    d01 = np.einsum("ij,ij->i", e0, e1)
    d11 = np.einsum("ij,ij->i", e1, e1)
    d20 = np.einsum("ij,ij->i", w, e0)
    d21 = np.einsum("ij,ij->i", w, e1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-12 * d00 * d11
    den_safe = np.where(ok, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den_safe
    u2 = (d00 * d21 - d01 * d20) / den_safe
    inside = ok & (v >= 0) & (u2 >= 0) & (v + u2 <= 1)
    best_q = a + v[:, None] * e0 + u2[:, None] * e1
    best_d2 = np.where(inside, np.einsum("ij,ij->i", p - best_q, p - best_q), np.inf)
    for s0, s1 in ((a, b), (b, c), (c, a)):
        e = s1 - s0
        ee = np.einsum("ij,ij->i", e, e)
        t = np.clip(np.einsum("ij,ij->i", p - s0, e) / np.maximum(ee, 1e-300), 0.0, 1.0)
        q = s0 + t[:, None] * e
        d2 = np.einsum("ij,ij->i", p - q, p - q)
        better = d2 < best_d2
        best_d2 = np.where(better, d2, best_d2)
        best_q = np.where(better[:, None], q, best_q)
    return best_d2, best_q


class TriangleSurface:
    """A triangle mesh prepared for exact closest-point queries.

    vertices (V,3) float, faces (F,3) int. Build once, query many times (ICP iterations).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k0: int = 8) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"a surface needs faces of shape (F,3), F > 0, got {self.faces.shape}")
        self.k0 = k0
        tri = self.vertices[self.faces]  # (F,3,3)
        self.triangles = tri
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        self.areas = norm[:, 0] / 2
        self.normals = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        centroids = tri.mean(axis=1)
        radius = np.linalg.norm(tri - centroids[:, None], axis=2).max(axis=1)
        self.centroids, self.radii = centroids, radius
        r_ref = float(np.median(radius)) or float(radius.max()) or 1.0
        level = np.ceil(np.log2(np.maximum(radius, r_ref) / r_ref)).astype(np.int64)
        self._buckets = []  # (tree, face ids, max radius), the most populated first
        for lv in sorted(np.unique(level), key=lambda x: -(level == x).sum()):
            ids = np.flatnonzero(level == lv)
            self._buckets.append((cKDTree(centroids[ids]), ids, float(radius[ids].max())))

    def closest(
        self, points: np.ndarray, hint: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact closest surface points: points (N,3) → distance (N,), point (N,3), face id (N,).

        hint (N,) face ids, e.g. the previous ICP iteration's answer: their exact distances
        seed the search bound (the result does not depend on it, only the time).
        """
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        N = len(q)
        best_d2 = np.full(N, np.inf)
        best_p = np.zeros((N, 3))
        best_f = np.full(N, -1, dtype=np.int64)
        if hint is not None:
            best_f[:] = hint
            tri = self.triangles[best_f]
            best_d2, best_p = closest_points_on_triangles(q, tri[:, 0], tri[:, 1], tri[:, 2])
        for tree, ids, rmax in self._buckets:
            nb = len(ids)
            active = np.arange(N)
            k = min(self.k0, nb)
            while active.size:
                still = []
                for chunk in np.array_split(active, active.size * k // _MAX_PAIRS + 1):
                    dd, ii = tree.query(q[chunk], k=k)
                    dd, ii = dd.reshape(len(chunk), k), ii.reshape(len(chunk), k)
                    self._update(q, chunk, ids[ii], best_d2, best_p, best_f)
                    # Unseen triangles have centroids ≥ dd[:, -1] away, so points ≥ dd[:, -1] − rmax.
                    if k < nb:
                        still.append(chunk[dd[:, -1] - rmax < np.sqrt(best_d2[chunk])])
                active = np.concatenate(still) if still else np.zeros(0, dtype=np.int64)
                k = min(2 * k, nb)
        return np.sqrt(best_d2), best_p, best_f

    def _update(
        self, q: np.ndarray, chunk: np.ndarray, f: np.ndarray,
        best_d2: np.ndarray, best_p: np.ndarray, best_f: np.ndarray,
    ) -> None:
        """Exact distances from q[chunk] to their candidate faces f (n,k), kept where closer.

        A cheap lower bound first: the plane distance h and the in-plane distance to the
        centroid minus the triangle's radius, sqrt(h² + max(0, lateral − r)²). Only pairs whose
        bound beats the best so far get the exact (costlier) point–triangle computation; for
        points far from a finely tessellated surface this skips nearly all candidates.
        """
        diff = q[chunk][:, None, :] - self.centroids[f]  # (n,k,3)
        h = np.einsum("nkj,nkj->nk", diff, self.normals[f])
        d2c = np.einsum("nkj,nkj->nk", diff, diff)
        lat = np.sqrt(np.maximum(d2c - h * h, 0.0))
        lb2 = h * h + np.maximum(lat - self.radii[f], 0.0) ** 2
        rows, cols = np.nonzero(lb2 < best_d2[chunk][:, None])
        if rows.size == 0:
            return
        faces = f[rows, cols]
        tri = self.triangles[faces]
        d2, cp = closest_points_on_triangles(q[chunk[rows]], tri[:, 0], tri[:, 1], tri[:, 2])
        full = np.full(f.shape, np.inf)
        full[rows, cols] = d2
        j = full.argmin(axis=1)
        cand = full[np.arange(len(chunk)), j]
        better = cand < best_d2[chunk]
        pair = np.full(f.shape, -1, dtype=np.int64)
        pair[rows, cols] = np.arange(len(rows))
        sel, pair_sel = chunk[better], pair[better, j[better]]
        best_d2[sel] = cand[better]
        best_p[sel] = cp[pair_sel]
        best_f[sel] = faces[pair_sel]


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
    of the current x_i, n_i its triangle's normal) in a scale σ, a rotation vector ω and a
    translation τ about the current centroid c and RMS radius ρ (so that all 7 unknowns are
    dimensionless and comparable), x' = c + ρ ((1 + σ) exp(ω) (x − c)/ρ + τ), and solves the
    trimmed least-squares problem (minimum-norm, so a symmetry such as a sphere's rotation
    stays where it is). It stops when |σ|, |ω| and |τ| fall below ``tol``.
    """
    src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim is the fraction of correspondences dropped, in [0, 1); got {trim}")
    s, R, t = (1.0, np.eye(3), np.zeros(3)) if init is None else init
    s, R, t = float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    n_keep = max(7, int(round(len(src) * (1.0 - trim))))
    converged, it, f = False, 0, None
    for it in range(1, max_iter + 1):
        x = s * src @ R.T + t
        dist, q, f = target.closest(x, hint=f)
        keep = np.argsort(dist, kind="stable")[:n_keep]
        A, r, c, rho = _point_to_plane_rows(x[keep], q[keep], target.normals[f[keep]], with_scale)
        if reverse_points is not None:
            rows, rr = _reverse_rows(s * src @ R.T + t, reverse_points, source_normals, R, c, rho, with_scale)
            A = np.concatenate([A, rows])
            r = np.concatenate([r, rr])
        delta = np.linalg.lstsq(A, -r, rcond=1e-10)[0]
        sigma, omega, tau = delta[0], delta[1:4], delta[4:]
        dR = _rotvec_to_matrix(omega)
        # x' = c + (1+σ) dR (x − c) + ρ τ applied on top of x = s R p + t.
        s, R, t = (1 + sigma) * s, dR @ R, (1 + sigma) * dR @ (t - c) + c + rho * tau
        if max(abs(sigma), np.abs(omega).max(), np.abs(tau).max()) < tol:
            converged = True
            break
    dist, _, _ = target.closest(s * src @ R.T + t, hint=f)
    rms = float(np.sqrt(np.mean(np.sort(dist)[:n_keep] ** 2)))
    return ICPResult(s, R, t, it, rms, converged)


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


def _reverse_rows(moved: np.ndarray, reverse_points: np.ndarray, source_normals: np.ndarray | None,
                  R: np.ndarray, c: np.ndarray, rho: float, with_scale: bool) -> tuple[np.ndarray, np.ndarray]:
    """The reverse term's rows and residuals: each target point pulls on its nearest moved
    source point (``moved`` (N,3)), point-to-plane with the source normals (rotated by R),
    else point-to-point (three rows a point), about the same c and ρ."""
    # Target points pull on their nearest source points: x_k + ρ(σ y_k + ω × y_k + τ) ≈ g_k.
    nearest = cKDTree(moved).query(reverse_points)[1]
    xr = moved[nearest]
    yr = (xr - c) / rho
    if source_normals is not None:
        nr = source_normals[nearest] @ R.T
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
