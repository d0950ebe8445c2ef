"""Brute-force references for the geometry of moomins.eval: every triangle, every voxel, every view.

Slow and plain on purpose; the tests compare the fast code against them on small inputs.
"""

from __future__ import annotations

import numpy as np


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


def brute_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P,) distance of each point to the closest of ALL triangles."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    M = len(faces)
    d2, _ = closest_points_on_triangles(
        np.repeat(points, M, axis=0), *(np.tile(tri[:, i], (len(points), 1)) for i in range(3)))
    return np.sqrt(d2.reshape(len(points), M).min(axis=1))


def brute_integrate(centres: np.ndarray, depths: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                    trunc: float) -> tuple[np.ndarray, np.ndarray]:
    """The TSDF rule of moomins.eval.tsdf voxel by voxel and view by view, float64: project the
    centre, take the nearest pixel's depth d (0 or outside the image: no observation), sdf = d − z,
    update where sdf >= −trunc with min(1, sdf / trunc). Returns (sum of updates, their count)."""
    n_views, height, width = depths.shape
    tsdf_sum, weight = np.zeros(len(centres)), np.zeros(len(centres))
    for i, p in enumerate(np.asarray(centres, dtype=np.float64)):
        for k in range(n_views):
            h = K @ (R[k] @ p + t[k])
            if h[2] <= 0:
                continue
            u, v = int(np.rint(h[0] / h[2])), int(np.rint(h[1] / h[2]))
            if not (0 <= u < width and 0 <= v < height) or depths[k, v, u] <= 0:
                continue
            sdf = depths[k, v, u] - h[2]
            if sdf >= -trunc:
                tsdf_sum[i] += min(1.0, sdf / trunc)
                weight[i] += 1
    return tsdf_sum, weight
