"""The data a synthetic object is made of (mesh, print, finish, rest faces, symmetries) and
the small mesh-building helpers that the object constructors share."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Finish:
    """How the surface reflects. roughness: GGX alpha of the specular lobe; conductor: the
    Mitsuba conductor preset of a metal; tint: (3,) linear factor on a metal's reflectance
    (None: the conductor's own colour)."""

    roughness: float
    conductor: str = "Cr"
    tint: tuple[float, float, float] | None = None


@dataclass
class ObjectModel:
    """A synthetic object. V vertices, F triangles; lengths in mm.

    vertices (V,3) float64, faces (F,3) int64 (counter-clockwise seen from outside),
    normals (V,3) unit float64, uv (V,2) or None, texture (Ht,Wt,3) uint8 RGB or None,
    colour (3,) linear albedo used without a texture, material: 'plastic' | 'paper' | 'metal',
    finish: its reflectance parameters.
    rest_normals (S,3) outward unit normals of the faces it can rest on, rest_heights (S,)
    distance of those planes from the origin, rest_weights (S,) default probabilities.
    symmetries_discrete: non-identity (4,4) transforms (mm); symmetries_continuous: BOP dicts.
    hull_points (P,3) or None: points whose convex hull contains the object, for the pile's
    collision tests; None uses the vertices (exact, but slow for finely tessellated round parts).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None
    colour: np.ndarray
    material: str
    finish: Finish
    rest_normals: np.ndarray
    rest_heights: np.ndarray
    rest_weights: np.ndarray
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[dict] = field(default_factory=list)
    hull_points: np.ndarray | None = None

    @property
    def radius(self) -> float:
        """Radius (mm) of the smallest origin-centred sphere containing the mesh."""
        return float(np.linalg.norm(self.vertices, axis=1).max())

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices (mm), the BOP ``diameter``."""
        v = self.vertices
        d2 = ((v[:, None, :] - v[None, :, :]) ** 2).sum(-1)
        return float(np.sqrt(d2.max()))


def scaled(model: ObjectModel, factor: float) -> ObjectModel:
    """The same object ``factor`` times larger: same print (UVs and texture), same finish."""
    if factor == 1.0:
        return model
    syms = []
    for T in model.symmetries_discrete:
        T = T.copy()
        T[:3, 3] *= factor
        syms.append(T)
    cont = [dict(s, offset=[factor * o for o in s.get("offset", [0.0, 0.0, 0.0])])
            for s in model.symmetries_continuous]
    hull = None if model.hull_points is None else model.hull_points * factor
    return replace(model, vertices=model.vertices * factor, rest_heights=model.rest_heights * factor,
                   symmetries_discrete=syms, symmetries_continuous=cont, hull_points=hull)


def orient(faces: np.ndarray, verts: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Flip triangles whose geometric normal points against ``outward`` (F,3)."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = np.cross(b - a, c - a)
    flip = (n * outward).sum(1) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces


def uv_from_texels(col_row: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Continuous texel positions (col, row), edges at integers, to BOP UVs (v up)."""
    h, w = shape
    return np.c_[col_row[:, 0] / w, 1.0 - col_row[:, 1] / h]


def ring(r: float, z: float, n: int) -> np.ndarray:
    """(n,3) points on the circle of radius ``r`` at height ``z``, the first on +x."""
    a = 2 * np.pi * np.arange(n) / n
    return np.c_[r * np.cos(a), r * np.sin(a), np.full(n, z)]
