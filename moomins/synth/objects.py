"""The three synthetic objects: meshes in millimetres, textures and symmetries.

Every mesh is built by an exact construction (no booleans, no extra dependencies), in the
object frame, centred on its bounding box. Vertices are duplicated wherever the surface has a
crease or a texture seam, so that per-vertex normals and UVs are well defined.

- ``die``: regular dodecahedron (SYN1 analogue), circumscribed diameter 40 mm, each face its
  own texture; the textures break all rotational symmetries.
- ``metal``: plain hexagon nut (XYZ-IBD analogue), 36 mm across flats, 19 mm thick, round
  chamfered bore; textureless rough conductor; symmetry group D6 (12 rotations, no continuous
  symmetry because the hexagon breaks the bore's rotational one).
- ``box``: 60 x 40 x 15 mm candy package (REAL1 analogue), printed on all sides.

UVs follow the BOP/OpenGL convention: u to the right, v = 0 at the BOTTOM row of the texture.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from moomins.errors import ConfigError
from moomins.synth import textures

OBJECTS = ("die", "metal", "box")


@dataclass
class ObjectModel:
    """A synthetic object. V vertices, F triangles; lengths in mm.

    vertices (V,3) float64, faces (F,3) int64 (counter-clockwise seen from outside),
    normals (V,3) unit float64, uv (V,2) or None, texture (Ht,Wt,3) uint8 RGB or None,
    colour (3,) linear albedo used without a texture, material: 'plastic' | 'paper' | 'metal'.
    rest_normals (S,3) outward unit normals of the faces it can rest on, rest_heights (S,)
    distance of those planes from the origin, rest_weights (S,) default probabilities.
    symmetries_discrete: non-identity (4,4) transforms (mm); symmetries_continuous: BOP dicts.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None
    colour: np.ndarray
    material: str
    rest_normals: np.ndarray
    rest_heights: np.ndarray
    rest_weights: np.ndarray
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[dict] = field(default_factory=list)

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


def _orient(faces: np.ndarray, verts: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Flip triangles whose geometric normal points against ``outward`` (F,3)."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = np.cross(b - a, c - a)
    flip = (n * outward).sum(1) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces


def _uv_from_texels(col_row: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Continuous texel positions (col, row), edges at integers, to BOP UVs (v up)."""
    h, w = shape
    return np.c_[col_row[:, 0] / w, 1.0 - col_row[:, 1] / h]


def make_die(diameter: float = 40.0, tile: int = 256) -> ObjectModel:
    """Regular dodecahedron with circumscribed ``diameter`` (mm) and 12 distinct face textures."""
    phi = (1 + 5 ** 0.5) / 2
    pts = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    for a in (-1, 1):
        for b in (-1, 1):
            pts += [(0, a / phi, b * phi), (a / phi, b * phi, 0), (a * phi, 0, b / phi)]
    P = np.array(pts, float) * (diameter / 2) / np.sqrt(3.0)
    # Face normals point at the vertices of the dual icosahedron.
    ico = []
    for a in (-1, 1):
        for b in (-1, 1):
            ico += [(0, a * phi, b), (a, 0, b * phi), (a * phi, b, 0)]
    normals = np.array(ico, float)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    cols, rows = 4, 3
    tex_shape = (rows * tile, cols * tile)
    atlas = np.zeros(tex_shape + (3,), np.uint8)
    V, N, UV, Fc = [], [], [], []
    margin = 0.06 * tile
    for k, n in enumerate(normals):
        d = P @ n
        idx = np.nonzero(d > d.max() - 1e-6 * diameter)[0]
        assert idx.size == 5
        c = P[idx].mean(0)
        up = (P[idx[0]] - c) / np.linalg.norm(P[idx[0]] - c)
        down = -up
        right = np.cross(n, down)  # right x down = -n: the tile is seen upright from outside
        ang = np.arctan2((P[idx] - c) @ (-up), (P[idx] - c) @ right)
        idx = idx[np.argsort(ang)]
        local = np.c_[(P[idx] - c) @ right, (P[idx] - c) @ down]
        scale = (tile / 2 - margin) / np.linalg.norm(local, axis=1).max()
        r0, c0 = divmod(k, cols)
        texel = np.c_[c0 * tile + tile / 2 + local[:, 0] * scale, r0 * tile + tile / 2 + local[:, 1] * scale]
        atlas[r0 * tile:(r0 + 1) * tile, c0 * tile:(c0 + 1) * tile] = textures.die_face_tile(k, tile)
        base = len(V)
        V.extend(P[idx])
        N.extend([n] * 5)
        UV.extend(_uv_from_texels(texel, tex_shape))
        Fc.extend([[base, base + i, base + i + 1] for i in range(1, 4)])
    V = np.array(V)
    Nv = np.array(N)
    faces = np.array(Fc, np.int64)
    faces = _orient(faces, V, Nv[faces[:, 0]])
    inradius = float((P @ normals[0]).max())
    return ObjectModel(
        name="die", vertices=V, faces=faces, normals=Nv, uv=np.array(UV), texture=atlas,
        colour=np.array([0.8, 0.8, 0.8]), material="plastic", rest_normals=normals,
        rest_heights=np.full(12, inradius), rest_weights=np.full(12, 1 / 12),
    )


def _ring(r: float, z: float, n: int) -> np.ndarray:
    a = 2 * np.pi * np.arange(n) / n
    return np.c_[r * np.cos(a), r * np.sin(a), np.full(n, z)]


def make_nut(across_flats: float = 36.0, thickness: float = 19.0, bore: float = 22.0,
             chamfer: float = 1.5, segments: int = 48) -> ObjectModel:
    """Hexagon nut (mm) with a 45-degree chamfered round bore, axis z, corners on +-x.

    ``segments`` (a multiple of 12) discretises the bore; its vertices lie at multiples of
    360/segments degrees, so the mesh is exactly invariant under the 12 rotations of D6.
    """
    if segments % 12:
        raise ConfigError(f"nut segments must be a multiple of 12, got {segments}")
    Rh = across_flats / np.sqrt(3.0)
    h2, r, rc = thickness / 2, bore / 2, bore / 2 + chamfer
    n, per = segments, segments // 6
    ang = 2 * np.pi * np.arange(n) / n
    V, N, F = [], [], []

    def add(verts: np.ndarray, norms: np.ndarray, tris: list[list[int]], outward: np.ndarray) -> None:
        base = len(V)
        t = np.array(tris, np.int64)
        F.extend(_orient(t, verts, outward) + base)
        V.extend(verts)
        N.extend(norms)

    hexa = np.c_[Rh * np.cos(np.arange(6) * np.pi / 3), Rh * np.sin(np.arange(6) * np.pi / 3)]
    for i in range(6):  # flat sides
        a, b = hexa[i], hexa[(i + 1) % 6]
        nrm = np.r_[(a + b) / 2, 0.0]
        nrm /= np.linalg.norm(nrm)
        q = np.array([[*a, h2], [*b, h2], [*b, -h2], [*a, -h2]])
        add(q, np.tile(nrm, (4, 1)), [[0, 1, 2], [0, 2, 3]], np.tile(nrm, (2, 1)))
    for s in (1.0, -1.0):  # annular faces between the hexagon and the chamfer ring
        ring = _ring(rc, s * h2, n)
        verts = np.vstack([np.c_[hexa, np.full(6, s * h2)], ring])
        tris = []
        for i in range(6):
            ci, cj = i, (i + 1) % 6
            r0 = 6 + i * per
            for k in range(per // 2):
                tris.append([ci, r0 + k, r0 + k + 1])
            mid = r0 + per // 2
            tris.append([ci, mid, cj])
            for k in range(per // 2, per):
                tris.append([cj, r0 + k, 6 + (i * per + k + 1) % n])
        nrm = np.array([0.0, 0.0, s])
        add(verts, np.tile(nrm, (len(verts), 1)), tris, np.tile(nrm, (len(tris), 1)))
    inward = -np.c_[np.cos(ang), np.sin(ang), np.zeros(n)]  # surface normal of the bore
    for s in (1.0, -1.0):  # 45-degree chamfers
        outer, inner = _ring(rc, s * h2, n), _ring(r, s * (h2 - chamfer), n)
        nrm = (inward + np.array([0.0, 0.0, s])) / np.sqrt(2.0)
        tris = [[k, (k + 1) % n, n + (k + 1) % n] for k in range(n)] + [[k, n + (k + 1) % n, n + k] for k in range(n)]
        tn = np.vstack([nrm, nrm])
        add(np.vstack([outer, inner]), np.vstack([nrm, nrm]), tris, tn)
    top, bot = _ring(r, h2 - chamfer, n), _ring(r, -(h2 - chamfer), n)  # the bore
    tris = [[k, (k + 1) % n, n + (k + 1) % n] for k in range(n)] + [[k, n + (k + 1) % n, n + k] for k in range(n)]
    add(np.vstack([top, bot]), np.vstack([inward, inward]), tris, np.vstack([inward, inward]))

    sym = []
    for flip in (False, True):
        for k in range(6):
            if not flip and k == 0:
                continue
            c, s_ = np.cos(k * np.pi / 3), np.sin(k * np.pi / 3)
            Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
            R = Rz @ np.diag([1.0, -1.0, -1.0]) if flip else Rz
            T = np.eye(4)
            T[:3, :3] = R
            sym.append(T)
    side_n = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.pi / 6 + np.arange(6) * np.pi / 3])
    rest_n = np.vstack([[0, 0, 1.0], [0, 0, -1.0], side_n])
    rest_h = np.r_[h2, h2, np.full(6, across_flats / 2)]
    # Nuts land on their flat faces far more often than on a side.
    rest_w = np.r_[0.4, 0.4, np.full(6, 0.2 / 6)]
    return ObjectModel(
        name="metal", vertices=np.array(V), faces=np.array(F, np.int64), normals=np.array(N), uv=None,
        texture=None, colour=np.array([0.62, 0.63, 0.65]), material="metal", rest_normals=rest_n,
        rest_heights=rest_h, rest_weights=rest_w, symmetries_discrete=sym,
    )


def make_box(size: tuple[float, float, float] = (60.0, 40.0, 15.0), density: float = 8.0) -> ObjectModel:
    """Candy package of ``size`` (mm, along x, y, z): front is +z, back -z.

    ``density`` is texels per mm. Rest faces: -z (front up), +z (upside down), +-y (on a side).
    """
    sx, sy, sz = (s / 2 for s in size)
    d = density
    pad = 16
    rects = {}
    # Atlas layout: front and back side by side, the four sides below them.
    fw, fh, lw, lh = int(size[0] * d), int(size[1] * d), int(size[1] * d), int(size[2] * d)
    rects["front"] = (0, 0, fw, fh)
    rects["back"] = (fw + pad, 0, fw, fh)
    rects["top"] = (0, fh + pad, fw, lh)  # +y
    rects["bottom"] = (fw + pad, fh + pad, fw, lh)  # -y
    rects["right"] = (0, fh + lh + 2 * pad, lw, lh)  # +x
    rects["left"] = (lw + pad, fh + lh + 2 * pad, lw, lh)  # -x
    shape = (fh + 2 * lh + 3 * pad, 2 * fw + pad)
    atlas = textures.package_atlas(rects, shape)
    # face: outward normal, "right" direction as seen from outside, half sizes along right/down.
    faces_def = {
        "front": ((0, 0, 1), (1, 0, 0)),
        "back": ((0, 0, -1), (-1, 0, 0)),
        "top": ((0, 1, 0), (1, 0, 0)),
        "bottom": ((0, -1, 0), (-1, 0, 0)),
        "right": ((1, 0, 0), (0, -1, 0)),
        "left": ((-1, 0, 0), (0, 1, 0)),
    }
    half = np.array([sx, sy, sz])
    V, N, UV, F = [], [], [], []
    for name, (n, rt) in faces_def.items():
        n, rt = np.array(n, float), np.array(rt, float)
        dn = np.cross(rt, n)  # right x down = -n
        hr, hd = np.abs(rt) @ half, np.abs(dn) @ half
        c = n * (np.abs(n) @ half)
        corners = [c - hr * rt - hd * dn, c + hr * rt - hd * dn, c + hr * rt + hd * dn, c - hr * rt + hd * dn]
        x, y, w, h = rects[name]
        texel = np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], float)
        base = len(V)
        V.extend(corners)
        N.extend([n] * 4)
        UV.extend(_uv_from_texels(texel, shape))
        F.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]])
    V, Nv = np.array(V), np.array(N)
    faces = _orient(np.array(F, np.int64), V, Nv[np.array(F)[:, 0]])
    rest_n = np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 1.0, 0], [0, -1.0, 0]])
    rest_h = np.array([sz, sz, sy, sy])
    return ObjectModel(
        name="box", vertices=V, faces=faces, normals=Nv, uv=np.array(UV), texture=atlas,
        colour=np.array([0.7, 0.7, 0.7]), material="paper", rest_normals=rest_n, rest_heights=rest_h,
        rest_weights=np.array([0.63, 0.27, 0.05, 0.05]),
    )


def make_object(name: str) -> ObjectModel:
    """The model named ``name`` (one of :data:`OBJECTS`)."""
    if name == "die":
        return make_die()
    if name == "metal":
        return make_nut()
    if name == "box":
        return make_box()
    raise ConfigError(f"unknown object={name!r}; choose one of {', '.join(OBJECTS)}")
