"""Camera intrinsics, the floor and the instance poses of a synthetic scene.

Frames: the camera is the OpenCV camera at the identity (x right, y down, z forward). The
floor frame F has its origin where the optical axis meets the floor, z pointing up (towards
the camera) and x along the camera's x; a camera tilt rotates the floor about the camera's
x axis through that point. Poses are T_c_o = T_c_f T_f_o (lengths in mm).

Two layouts:
- ``resting``: every instance rests on one of the object's support faces with a random
  in-plane rotation, and no two instances overlap in the image (separating-axis test on
  the convex hulls of the projected vertices, with a gap in pixels). Used for convex objects.
- ``pile``: instances are dropped one after another onto the floor and onto each other: a
  random tilted resting pose and position in a disc, lowered from above until its convex hull
  would touch the floor or an earlier instance (separating-axis test in 3D). They never
  intersect in 3D and occlude each other in the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from moomins.errors import ConfigError
from moomins.synth.model import ObjectModel

REFERENCE_WIDTH = 640  # focal lengths are given for this width and scale with the image


def intrinsics(width: int, height: int, focal: float) -> np.ndarray:
    """(3,3) K: ``focal`` px at 640 px width scaled to ``width``, principal point centred.

    The same view at any resolution: fx = focal * W / 640, cx = (W - 1) / 2 (pixel centres at
    integers), so a 320x240 scene is a 2x downscale of the 640x480 one.
    """
    f = focal * width / REFERENCE_WIDTH
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


@dataclass
class Floor:
    """Floor frame in the camera: R_c_f (3,3), t_c_f (3,) mm; floor z = 0 is the plane."""

    R: np.ndarray
    t: np.ndarray

    def to_camera(self, R_f_o: np.ndarray, t_f_o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.R @ R_f_o, self.R @ t_f_o + self.t

    def ray_hits(self, K: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Floor-frame (N,2) points where the rays through pixels ``uv`` (N,2) meet the floor."""
        d = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T  # camera-frame directions
        n = self.R[:, 2]
        s = (n @ self.t) / (d @ n)
        if np.any(s <= 0):
            raise ConfigError("the floor is not below every image corner; reduce tilt=")
        p = d * s[:, None]
        return ((p - self.t) @ self.R)[:, :2]


def floor_frame(distance: float, tilt_deg: float) -> Floor:
    """Floor ``distance`` mm ahead along the optical axis, tilted by ``tilt_deg`` about x."""
    a = np.deg2rad(tilt_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return Floor(R=Rx @ np.diag([1.0, -1.0, -1.0]), t=np.array([0.0, 0.0, float(distance)]))


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation taking unit vector a to unit vector b."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half turn about any axis perpendicular to a
        p = np.eye(3)[np.argmin(np.abs(a))]
        u = np.cross(a, p)
        u /= np.linalg.norm(u)
        return 2 * np.outer(u, u) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _rest_rotation(model: ObjectModel, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """R_f_o putting a random support face down with a random yaw, and its height (mm)."""
    k = rng.choice(len(model.rest_weights), p=model.rest_weights / model.rest_weights.sum())
    R = _rot_z(rng.uniform(0, 2 * np.pi)) @ _align(model.rest_normals[k], np.array([0.0, 0.0, -1.0]))
    return R, float(model.rest_heights[k])


def _hull2d(p: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise, in image coordinates) of (N,2) points."""
    p = np.unique(p, axis=0)
    if len(p) < 3:
        return p
    return p[ConvexHull(p).vertices]


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def _grow(poly: np.ndarray, d: float) -> np.ndarray:
    """The polygon scaled about its centroid so that its mean radius grows by ``d``."""
    c = poly.mean(0)
    r = np.linalg.norm(poly - c, axis=1).mean()
    return c + (poly - c) * (r + d) / max(r, 1e-9)


def _polys_apart(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """True if convex polygons a, b are separated by at least ``gap`` along an edge normal."""
    for poly in (a, b):
        e = np.roll(poly, -1, axis=0) - poly
        axes = np.c_[e[:, 1], -e[:, 0]]
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        pa, pb = a @ axes.T, b @ axes.T
        if np.any((pa.max(0) + gap <= pb.min(0)) | (pb.max(0) + gap <= pa.min(0))):
            return True
    return False


def _project(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = p @ K.T
    return q[:, :2] / q[:, 2:3]


def floor_region(K: np.ndarray, width: int, height: int, floor: Floor) -> tuple[np.ndarray, np.ndarray]:
    """Floor-frame box (lo (2,), hi (2,), mm) containing the floor seen by the image."""
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], float)
    xy = floor.ray_hits(K, corners)
    return xy.min(0), xy.max(0)


def place_resting(model: ObjectModel, n: int, K: np.ndarray, width: int, height: int, floor: Floor,
                  rng: np.random.Generator, gap_px: float, margin_px: float,
                  max_tries: int = 4000) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` poses T_c_o (R (3,3), t (3,) mm) resting on the floor, disjoint in the image."""
    lo, hi = floor_region(K, width, height, floor)
    lift = 1e-3 * model.radius  # keeps the resting face off the floor plane (no coplanar faces)
    # Random sequential packing jams near half the area: fail at once rather than after
    # thousands of rejections when the instances clearly cannot fit.
    area = 0.0
    for _ in range(8):
        R_f, h = _rest_rotation(model, rng)
        R, t = floor.to_camera(R_f, np.r_[(lo + hi) / 2, h + lift])
        poly = _hull2d(_project(K, model.vertices @ R.T + t))
        area += _area(_grow(poly, gap_px / 2)) / 8
    if n * area > 0.45 * width * height:
        raise ConfigError(
            f"instances={n} {model.name}s cover {n * area / (width * height):.0%} of the image; at most "
            "~45% fits without overlap: lower instances= or raise distance="
        )
    poses, polys = [], []
    centres = np.zeros((0, 2))
    radii = np.zeros(0)
    for i in range(n):
        for _ in range(max_tries):
            R_f, h = _rest_rotation(model, rng)
            xy = rng.uniform(lo, hi)
            R, t = floor.to_camera(R_f, np.r_[xy, h + lift])
            uv = _project(K, model.vertices @ R.T + t)
            if (uv.min(0) < margin_px).any() or (uv.max(0) > np.array([width - 1, height - 1]) - margin_px).any():
                continue
            poly = _hull2d(uv)
            c = poly.mean(0)
            r = float(np.linalg.norm(poly - c, axis=1).max())
            # Only polygons whose bounding circles come within the gap need the exact test.
            close = np.nonzero(np.linalg.norm(centres - c, axis=1) < radii + r + gap_px)[0]
            if all(_polys_apart(poly, polys[k], gap_px) for k in close):
                break
        else:
            raise ConfigError(
                f"could place only {i} of instances={n} {model.name}s without overlap in a "
                f"{width}x{height} image; lower instances= or raise distance="
            )
        poses.append((R, t))
        polys.append(poly)
        centres = np.vstack([centres, c])
        radii = np.r_[radii, r]
    return poses


@dataclass
class _Hull:
    """Convex hull of a mesh for 3D separating-axis tests (object frame)."""

    points: np.ndarray  # (P,3)
    normals: np.ndarray  # (A,3) unique face directions
    edges: np.ndarray  # (E,3) unique edge directions


def _unique_dirs(d: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    out: list[np.ndarray] = []
    for v in d:
        if not any(abs(abs(v @ u) - 1) < tol for u in out):
            out.append(v)
    return np.array(out)


def _crease_edges(hull: ConvexHull) -> np.ndarray:
    """Directions (E,3) of the hull's edges between facets that are not coplanar."""
    out = []
    for i, simplex in enumerate(hull.simplices):
        for k, j in enumerate(hull.neighbors[i]):
            if j > i and abs(hull.equations[i, :3] @ hull.equations[j, :3]) < 1 - 1e-9:
                a, b = np.delete(simplex, k)
                out.append(hull.points[b] - hull.points[a])
    return np.array(out)


def convex_hull(model: ObjectModel) -> _Hull:
    """The object's collision hull: of its ``hull_points`` where it has them, else of its vertices."""
    if model.hull_points is not None:
        # Only the creases: the diagonals that triangulate a 16-gon's flat facets would square
        # the edge pairs to test for no gain.
        hull = ConvexHull(model.hull_points)
        edges = _unique_dirs(_crease_edges(hull))
        return _Hull(model.hull_points[hull.vertices], _unique_dirs(hull.equations[:, :3]), edges)
    hull = ConvexHull(model.vertices)
    pts = model.vertices[hull.vertices]
    normals = _unique_dirs(hull.equations[:, :3])
    tri = model.vertices[hull.simplices]
    e = np.concatenate([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]])
    # Triangulation diagonals inside flat facets add axes that are not needed; extra axes
    # never make the test wrong (any axis that separates, separates), only a little slower.
    # They stay for the meshes of the original objects, so that their piles stay as they were.
    edges = _unique_dirs(e[np.linalg.norm(e, axis=1) > 1e-9])
    return _Hull(pts, normals, edges)


def _hulls_intersect(h: _Hull, Ra: np.ndarray, ta: np.ndarray, Rb: np.ndarray, tb: np.ndarray,
                     clearance: float) -> bool:
    """True unless some separating axis separates the two posed hulls by ``clearance`` mm."""
    pa, pb = h.points @ Ra.T + ta, h.points @ Rb.T + tb

    def separated(axes: np.ndarray) -> bool:
        sa, sb = pa @ axes.T, pb @ axes.T
        return bool(((sa.max(0) + clearance <= sb.min(0)) | (sb.max(0) + clearance <= sa.min(0))).any())

    # The face normals first: they settle most tests, and the edge pairs (E^2 axes) are costly.
    if separated(np.concatenate([h.normals @ Ra.T, h.normals @ Rb.T])):
        return False
    ea, eb = h.edges @ Ra.T, h.edges @ Rb.T
    cross = np.cross(ea[:, None, :], eb[None, :, :]).reshape(-1, 3)
    nrm = np.linalg.norm(cross, axis=1)
    return not separated(cross[nrm > 1e-6] / nrm[nrm > 1e-6, None])


def place_pile(model: ObjectModel, n: int, K: np.ndarray, width: int, height: int, floor: Floor,
               rng: np.random.Generator, pile_radius: float, max_tilt_deg: float, margin_px: float,
               max_tries: int = 400) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` poses T_c_o of instances dropped into a pile of ``pile_radius`` mm on the floor."""
    hull = convex_hull(model)
    rad = model.radius
    step = 0.1 * rad
    placed_f: list[tuple[np.ndarray, np.ndarray]] = []  # floor-frame poses
    poses = []
    for i in range(n):
        for _ in range(max_tries):
            R_rest, _ = _rest_rotation(model, rng)
            axis = np.r_[rng.normal(size=2), 0.0]
            axis /= np.linalg.norm(axis)
            tilt = np.deg2rad(rng.uniform(0, max_tilt_deg))
            K_ax = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R_tilt = np.eye(3) + np.sin(tilt) * K_ax + (1 - np.cos(tilt)) * K_ax @ K_ax
            R_f = R_tilt @ R_rest
            rr = pile_radius * np.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            xy = np.array([rr * np.cos(phi), rr * np.sin(phi)])
            floor_h = -float((hull.points @ R_f.T)[:, 2].min()) + 1e-3 * rad
            near = [(R, t) for R, t in placed_f if np.linalg.norm(t[:2] - xy) < 2 * rad]
            top = max([t[2] for _, t in near], default=0.0) + 2 * rad + step
            z = max(top, floor_h)
            # Lower in steps until the next step would collide, then bisect the contact.
            hit = lambda zz: any(_hulls_intersect(hull, R_f, np.r_[xy, zz], R, t, 0.02 * rad) for R, t in near)
            if hit(z):
                continue
            while z - step > floor_h and not hit(z - step):
                z -= step
            if z - step <= floor_h and not hit(floor_h):
                z = floor_h
            else:
                lo_z, hi_z = max(z - step, floor_h), z
                for _ in range(12):
                    mid = (lo_z + hi_z) / 2
                    lo_z, hi_z = (lo_z, mid) if not hit(mid) else (mid, hi_z)
                z = hi_z
            t_f = np.r_[xy, z]
            R, t = floor.to_camera(R_f, t_f)
            uv = _project(K, model.vertices @ R.T + t)
            if (uv.min(0) < margin_px).any() or (uv.max(0) > np.array([width - 1, height - 1]) - margin_px).any():
                continue
            break
        else:
            raise ConfigError(
                f"could place only {i} of instances={n} {model.name}s in the pile inside a "
                f"{width}x{height} image; lower instances= or pile_radius=, or raise distance="
            )
        placed_f.append((R_f, t_f))
        poses.append((R, t))
    return poses
