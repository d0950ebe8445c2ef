"""The three synthetic objects: meshes in millimetres, prints, finishes and symmetries.

Every mesh is built by an exact construction (no booleans, no extra dependencies), in the
object frame, centred on its bounding box. Vertices are duplicated wherever the surface has a
crease or a texture seam, so that per-vertex normals and UVs are well defined.

- ``die``: regular dodecahedron (SYN1 analogue), circumscribed diameter 40 mm, each face its
  own texture; the textures break all rotational symmetries.
- ``metal``: a textureless rough-metal part (XYZ-IBD analogue): the hexagon ``nut`` or the
  flanged ``bushing`` (:mod:`moomins.synth.metal_parts`).
- ``box``: 60 x 40 x 15 mm candy package (REAL1 analogue), printed on all sides.

``print`` selects the die's face designs, the package's design or the metal's finish (0: the
original ones); ``size`` scales the whole object. UVs follow the BOP/OpenGL convention: u to
the right, v = 0 at the BOTTOM row of the texture.
"""

from __future__ import annotations

import numpy as np

from moomins.errors import ConfigError
from moomins.synth.box_prints import package_atlas
from moomins.synth.die_prints import die_face_tile
from moomins.synth.metal_parts import make_bushing, make_nut
from moomins.synth.model import Finish, ObjectModel, orient, scaled, uv_from_texels

OBJECTS = ("die", "metal", "box")
SHAPES = {"die": ("dodecahedron",), "metal": ("nut", "bushing"), "box": ("pack",)}


def _print_roughness(print_id: int, original: float, low: float, high: float) -> float:
    """The GGX roughness of a printed surface: ``original`` for print 0, else drawn in [low, high]."""
    if print_id == 0:
        return original
    return float(np.random.default_rng([print_id, 3]).uniform(low, high))


def make_die(diameter: float = 40.0, tile: int = 256, print_id: int = 0) -> ObjectModel:
    """Regular dodecahedron with circumscribed ``diameter`` (mm) and 12 distinct face textures
    of print ``print_id``."""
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
        atlas[r0 * tile:(r0 + 1) * tile, c0 * tile:(c0 + 1) * tile] = die_face_tile(k, tile, print_id)
        base = len(V)
        V.extend(P[idx])
        N.extend([n] * 5)
        UV.extend(uv_from_texels(texel, tex_shape))
        Fc.extend([[base, base + i, base + i + 1] for i in range(1, 4)])
    V = np.array(V)
    Nv = np.array(N)
    faces = np.array(Fc, np.int64)
    faces = orient(faces, V, Nv[faces[:, 0]])
    inradius = float((P @ normals[0]).max())
    return ObjectModel(
        name="die", vertices=V, faces=faces, normals=Nv, uv=np.array(UV), texture=atlas,
        colour=np.array([0.8, 0.8, 0.8]), material="plastic",
        finish=Finish(roughness=_print_roughness(print_id, 0.2, 0.12, 0.35)), rest_normals=normals,
        rest_heights=np.full(12, inradius), rest_weights=np.full(12, 1 / 12),
    )


def package_layout(size: tuple[float, float, float], density: float
                   ) -> tuple[dict[str, tuple[int, int, int, int]], tuple[int, int]]:
    """The package's texture atlas: each face's texel rectangle (col0, row0, width, height)
    and the atlas shape (rows, cols). Front and back side by side, the four sides below them."""
    d, pad = density, 16
    fw, fh, lw, lh = int(size[0] * d), int(size[1] * d), int(size[1] * d), int(size[2] * d)
    rects = {
        "front": (0, 0, fw, fh),
        "back": (fw + pad, 0, fw, fh),
        "top": (0, fh + pad, fw, lh),  # +y
        "bottom": (fw + pad, fh + pad, fw, lh),  # -y
        "right": (0, fh + lh + 2 * pad, lw, lh),  # +x
        "left": (lw + pad, fh + lh + 2 * pad, lw, lh),  # -x
    }
    return rects, (fh + 2 * lh + 3 * pad, 2 * fw + pad)


def make_box(size: tuple[float, float, float] = (60.0, 40.0, 15.0), density: float = 8.0,
             print_id: int = 0) -> ObjectModel:
    """Candy package of ``size`` (mm, along x, y, z) in print ``print_id``: front is +z, back -z.

    ``density`` is texels per mm. Rest faces: -z (front up), +z (upside down), +-y (on a side).
    """
    sx, sy, sz = (s / 2 for s in size)
    rects, shape = package_layout(size, density)
    atlas = package_atlas(rects, shape, print_id)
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
        UV.extend(uv_from_texels(texel, shape))
        F.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]])
    V, Nv = np.array(V), np.array(N)
    faces = orient(np.array(F, np.int64), V, Nv[np.array(F)[:, 0]])
    rest_n = np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 1.0, 0], [0, -1.0, 0]])
    rest_h = np.array([sz, sz, sy, sy])
    return ObjectModel(
        name="box", vertices=V, faces=faces, normals=Nv, uv=np.array(UV), texture=atlas,
        colour=np.array([0.7, 0.7, 0.7]), material="paper",
        finish=Finish(roughness=_print_roughness(print_id, 0.45, 0.3, 0.6)), rest_normals=rest_n, rest_heights=rest_h,
        rest_weights=np.array([0.63, 0.27, 0.05, 0.05]),
    )


def make_object(name: str, shape: str = "", print_id: int = 0, size: float = 1.0) -> ObjectModel:
    """The model named ``name`` (one of :data:`OBJECTS`) of ``shape`` (one of its
    :data:`SHAPES`; '' = the first), print ``print_id`` and ``size`` times the original size."""
    if name not in OBJECTS:
        raise ConfigError(f"unknown object={name!r}; choose one of {', '.join(OBJECTS)}")
    shape = shape or SHAPES[name][0]
    if shape not in SHAPES[name]:
        raise ConfigError(f"unknown shape={shape!r} for object={name}; choose one of {', '.join(SHAPES[name])}")
    if name == "die":
        model = make_die(print_id=print_id)
    elif name == "box":
        model = make_box(print_id=print_id)
    elif shape == "nut":
        model = make_nut(print_id=print_id)
    else:
        model = make_bushing(print_id=print_id)
    return scaled(model, size)
