"""The textureless metal parts (XYZ-IBD analogues) and their finishes.

- ``nut``: plain hexagon nut, 36 mm across flats, 19 mm thick, round chamfered bore; symmetry
  group D6 (12 rotations, no continuous symmetry because the hexagon breaks the bore's one).
- ``bushing``: flanged bushing, a cylinder with a collar at one end and a chamfered bore through
  it; continuous symmetry about its axis, none else (the collar tells its ends apart).

Both have their axis on z and are centred on their bounding box. A finish (conductor, GGX
roughness, tint) is drawn from the print number; print 0 is the original chromium.
"""

from __future__ import annotations

import numpy as np

from moomins.errors import ConfigError
from moomins.synth.model import Finish, ObjectModel, orient, ring

SHAPES = ("nut", "bushing")
_COLOUR = np.array([0.62, 0.63, 0.65])
_CONDUCTORS = ("Cr", "Al", "Ag", "Ni_palik", "W", "Rh")
_BRASS = (1.0, 0.8, 0.45)


def metal_finish(print_id: int) -> Finish:
    """The finish of print ``print_id``: chromium at alpha 0.15 for print 0, else a grey
    conductor, roughness from polished to blasted and, one print in four, a brass-like tint."""
    if print_id == 0:
        return Finish(roughness=0.15, conductor="Cr")
    rng = np.random.default_rng([print_id, 5])
    conductor = str(rng.choice(_CONDUCTORS))
    roughness = float(rng.uniform(0.06, 0.35))
    if rng.uniform() < 0.25:
        tint = tuple(float(c * rng.uniform(0.9, 1.0)) for c in _BRASS)
    else:
        tint = tuple(float(v) for v in rng.uniform(0.85, 1.0, 3))
    return Finish(roughness=roughness, conductor=conductor, tint=tint)  # type: ignore[arg-type]


def band_triangles(n: int) -> list[list[int]]:
    """Triangles joining ring 0 (vertices 0..n-1) to ring 1 (n..2n-1) all the way round."""
    return [[k, (k + 1) % n, n + (k + 1) % n] for k in range(n)] + [[k, n + (k + 1) % n, n + k] for k in range(n)]


class _Mesh:
    """Vertices, normals and outward triangles, appended one patch at a time."""

    def __init__(self) -> None:
        self.V: list[np.ndarray] = []
        self.N: list[np.ndarray] = []
        self.F: list[np.ndarray] = []

    def add(self, verts: np.ndarray, norms: np.ndarray, tris: list[list[int]], outward: np.ndarray) -> None:
        t = np.array(tris, np.int64)
        self.F.extend(orient(t, verts, outward) + len(self.V))
        self.V.extend(verts)
        self.N.extend(norms)


def _d6() -> list[np.ndarray]:
    """The 11 non-identity rotations of D6 about z (with half turns about x) as (4,4)."""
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
    return sym


def _annulus_to_hexagon(hexa: np.ndarray, rc: float, z: float, n: int) -> tuple[np.ndarray, list[list[int]]]:
    """The flat face between a hexagon (6,2) and a concentric ring of n points at height z."""
    per = n // 6
    verts = np.vstack([np.c_[hexa, np.full(6, z)], ring(rc, z, n)])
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
    return verts, tris


def make_nut(across_flats: float = 36.0, thickness: float = 19.0, bore: float = 22.0,
             chamfer: float = 1.5, segments: int = 48, print_id: int = 0) -> ObjectModel:
    """Hexagon nut (mm) with a 45-degree chamfered round bore, axis z, corners on +-x.

    ``segments`` (a multiple of 12) discretises the bore; its vertices lie at multiples of
    360/segments degrees, so the mesh is exactly invariant under the 12 rotations of D6.
    """
    if segments % 12:
        raise ConfigError(f"nut segments must be a multiple of 12, got {segments}")
    Rh = across_flats / np.sqrt(3.0)
    h2, r, rc = thickness / 2, bore / 2, bore / 2 + chamfer
    n = segments
    ang = 2 * np.pi * np.arange(n) / n
    mesh = _Mesh()
    hexa = np.c_[Rh * np.cos(np.arange(6) * np.pi / 3), Rh * np.sin(np.arange(6) * np.pi / 3)]
    for i in range(6):  # flat sides
        a, b = hexa[i], hexa[(i + 1) % 6]
        nrm = np.r_[(a + b) / 2, 0.0]
        nrm /= np.linalg.norm(nrm)
        q = np.array([[*a, h2], [*b, h2], [*b, -h2], [*a, -h2]])
        mesh.add(q, np.tile(nrm, (4, 1)), [[0, 1, 2], [0, 2, 3]], np.tile(nrm, (2, 1)))
    for s in (1.0, -1.0):  # annular faces between the hexagon and the chamfer ring
        verts, tris = _annulus_to_hexagon(hexa, rc, s * h2, n)
        nrm = np.array([0.0, 0.0, s])
        mesh.add(verts, np.tile(nrm, (len(verts), 1)), tris, np.tile(nrm, (len(tris), 1)))
    inward = -np.c_[np.cos(ang), np.sin(ang), np.zeros(n)]  # surface normal of the bore
    for s in (1.0, -1.0):  # 45-degree chamfers
        outer, inner = ring(rc, s * h2, n), ring(r, s * (h2 - chamfer), n)
        nrm = (inward + np.array([0.0, 0.0, s])) / np.sqrt(2.0)
        tn = np.vstack([nrm, nrm])
        mesh.add(np.vstack([outer, inner]), np.vstack([nrm, nrm]), band_triangles(n), tn)
    top, bot = ring(r, h2 - chamfer, n), ring(r, -(h2 - chamfer), n)  # the bore
    mesh.add(np.vstack([top, bot]), np.vstack([inward, inward]), band_triangles(n), np.vstack([inward, inward]))

    side_n = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.pi / 6 + np.arange(6) * np.pi / 3])
    rest_n = np.vstack([[0, 0, 1.0], [0, 0, -1.0], side_n])
    rest_h = np.r_[h2, h2, np.full(6, across_flats / 2)]
    # Nuts land on their flat faces far more often than on a side.
    rest_w = np.r_[0.4, 0.4, np.full(6, 0.2 / 6)]
    return _metal_model(mesh, print_id, rest_n, rest_h, rest_w, symmetries_discrete=_d6())


def _revolve(mesh: _Mesh, profile: np.ndarray, n: int) -> None:
    """Add the surface swept by a closed counter-clockwise (rho, z) polygon about z: one band
    of ``n`` quads per edge, each with its own normals (a crease at every profile corner)."""
    ang = 2 * np.pi * np.arange(n) / n
    for (r0, z0), (r1, z1) in zip(profile, np.roll(profile, -1, axis=0)):
        nr, nz = z1 - z0, -(r1 - r0)  # outward normal of a counter-clockwise edge
        length = np.hypot(nr, nz)
        nrm = np.c_[nr / length * np.cos(ang), nr / length * np.sin(ang), np.full(n, nz / length)]
        norms = np.vstack([nrm, nrm])
        tris = band_triangles(n)
        mesh.add(np.vstack([ring(r0, z0, n), ring(r1, z1, n)]), norms, tris, norms[np.array(tris)[:, 0]])


def make_bushing(flange_diameter: float = 36.0, body_diameter: float = 26.0, bore: float = 16.0,
                 length: float = 26.0, flange: float = 5.0, chamfer: float = 1.0, segments: int = 64,
                 print_id: int = 0) -> ObjectModel:
    """Flanged bushing (mm): a body cylinder of ``length`` with a collar of ``flange``
    thickness at +z, a bore chamfered by 45 degrees at both ends, axis z."""
    if not bore / 2 + chamfer < body_diameter / 2 < flange_diameter / 2 or not 0 < flange < length:
        raise ConfigError("bushing: need bore/2 + chamfer < body radius < flange radius and 0 < flange < length")
    Rf, Rb, r, h2, c = flange_diameter / 2, body_diameter / 2, bore / 2, length / 2, chamfer
    profile = np.array([[r + c, -h2], [Rb, -h2], [Rb, h2 - flange], [Rf, h2 - flange], [Rf, h2],
                        [r + c, h2], [r, h2 - c], [r, -h2 + c]])
    mesh = _Mesh()
    _revolve(mesh, profile, segments)
    # On its side it lies on the line from the body's end rim to the collar's rim.
    side = np.array([length - flange, -(Rf - Rb)]) / np.hypot(length - flange, Rf - Rb)
    rest_n = np.array([[0, 0, -1.0], [0, 0, 1.0], [side[0], 0.0, side[1]]])
    rest_h = np.r_[h2, h2, side[0] * Rb - side[1] * h2]
    rest_w = np.r_[0.35, 0.35, 0.3]
    # Collision hull: 16-gons around the collar and the body's end (at most 0.02 R too large):
    # the hull of the fine mesh has ~E^2 edge-pair axes and makes the pile ~20x slower.
    k = 1 / np.cos(np.pi / 16)
    hull = np.vstack([ring(k * Rf, h2, 16), ring(k * Rf, h2 - flange, 16), ring(k * Rb, -h2, 16)])
    model = _metal_model(mesh, print_id, rest_n, rest_h, rest_w,
                         symmetries_continuous=[{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}])
    model.hull_points = hull
    return model


def _metal_model(mesh: _Mesh, print_id: int, rest_n: np.ndarray, rest_h: np.ndarray, rest_w: np.ndarray,
                 symmetries_discrete: list[np.ndarray] | None = None,
                 symmetries_continuous: list[dict] | None = None) -> ObjectModel:
    finish = metal_finish(print_id)
    colour = _COLOUR if finish.tint is None else _COLOUR * np.array(finish.tint)
    return ObjectModel(
        name="metal", vertices=np.array(mesh.V), faces=np.array(mesh.F, np.int64), normals=np.array(mesh.N),
        uv=None, texture=None, colour=colour, material="metal", finish=finish, rest_normals=rest_n,
        rest_heights=rest_h, rest_weights=rest_w, symmetries_discrete=symmetries_discrete or [],
        symmetries_continuous=symmetries_continuous or [],
    )
