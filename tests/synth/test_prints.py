"""The objects' variants: prints of the die and the box, finishes of the metal, the bushing, size."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest
from scipy.spatial import Delaunay

from moomins.synth.layout import convex_hull
from moomins.synth.metal_parts import metal_finish
from moomins.synth.objects import make_object, package_layout


def _digest(*arrays: np.ndarray | None) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def test_print_zero_is_the_original_object() -> None:
    """Digests of the objects as the generator made them before prints existed (cv2 5.1.0,
    numpy 2.4.6): print 0 must keep every scene made before byte for byte. A cv2 upgrade
    that changes anti-aliased drawing shows up here first."""
    originals = {"die": "44bea02b9a0683c3", "box": "08ebc0e9dd3e0fac", "metal": "197cd6ac8cc565d2"}
    for name, digest in originals.items():
        m = make_object(name)
        assert _digest(m.vertices, m.faces, m.normals, m.uv, m.texture) == digest, name


def _die_tiles(print_id: int) -> np.ndarray:
    tex = make_object("die", print_id=print_id).texture
    return tex.reshape(3, 256, 4, 256, 3).transpose(0, 2, 1, 3, 4).reshape(12, 256, 256, 3).astype(float)


@pytest.mark.parametrize("print_id", [1, 2, 3, 4])
def test_every_die_print_keeps_twelve_distinct_sharp_faces(print_id: int) -> None:
    tiles = _die_tiles(print_id)
    # Only the inscribed pentagon of a tile is seen; compare inside its incircle.
    yy, xx = np.mgrid[0:256, 0:256]
    seen = np.hypot(xx - 128, yy - 128) < 90
    diff = np.abs(tiles[:, None] - tiles[None])[:, :, seen].mean(-1).mean(-1)
    assert diff[~np.eye(12, dtype=bool)].min() > 20
    sift = cv2.SIFT_create()
    for t in tiles.astype(np.uint8):
        assert len(sift.detect(cv2.cvtColor(t, cv2.COLOR_RGB2GRAY), None)) > 40
        # No face looks the same after a half turn (the die's symmetries stay broken).
        assert np.abs(t.astype(float) - np.rot90(t, 2))[seen].mean() > 30


def test_die_prints_differ_from_each_other() -> None:
    atlases = [_die_tiles(p) for p in (0, 1, 2, 3)]
    for i in range(4):
        for j in range(i + 1, 4):
            assert np.abs(atlases[i] - atlases[j]).mean() > 30, (i, j)
    assert np.array_equal(_die_tiles(5), _die_tiles(5))  # a print depends on its number only


def _box_faces(print_id: int) -> dict[str, np.ndarray]:
    rects, _ = package_layout((60.0, 40.0, 15.0), 8.0)
    tex = make_object("box", print_id=print_id).texture
    return {k: tex[y:y + h, x:x + w].astype(float) for k, (x, y, w, h) in rects.items()}


@pytest.mark.parametrize("print_id", [1, 2, 3])
def test_every_box_print_covers_all_sides_without_half_turn_symmetry(print_id: int) -> None:
    faces = _box_faces(print_id)
    original = _box_faces(0)
    assert sorted(faces) == ["back", "bottom", "front", "left", "right", "top"]
    for name, f in faces.items():
        assert f.std() > 25, f"{name} is not printed"
        assert np.abs(f - f[::-1, ::-1]).mean() > 15, f"{name} looks the same after a half turn"
        assert np.abs(f - original[name]).mean() > 20, f"{name} is the original design"
    assert np.abs(faces["front"] - faces["back"]).mean() > 40


def test_metal_finishes() -> None:
    assert metal_finish(0).conductor == "Cr" and metal_finish(0).roughness == 0.15 and metal_finish(0).tint is None
    finishes = [metal_finish(p) for p in range(1, 9)]
    assert len({(f.conductor, f.roughness) for f in finishes}) == 8
    assert all(0.05 < f.roughness < 0.4 and f.tint is not None for f in finishes)
    assert metal_finish(3) == metal_finish(3)
    nut = make_object("metal", print_id=3)
    assert nut.finish == metal_finish(3) and np.array_equal(nut.vertices, make_object("metal").vertices)


def test_bushing_geometry_symmetry_and_collision_hull() -> None:
    b = make_object("metal", "bushing")
    assert np.ptp(b.vertices[:, 2]) == pytest.approx(26.0)
    assert np.ptp(b.vertices[:, 0]) == pytest.approx(36.0)  # the collar
    # Exactly invariant under its tessellation's turns; the collar breaks the end-for-end flip.
    a = 2 * np.pi / 64
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = b.vertices @ Rz.T
    assert np.sqrt(((moved[:, None] - b.vertices[None]) ** 2).sum(-1)).min(1).max() < 1e-9
    flipped = b.vertices * np.array([1.0, -1.0, -1.0])
    assert np.sqrt(((flipped[:, None] - b.vertices[None]) ** 2).sum(-1)).min(1).max() > 3.0
    assert b.symmetries_continuous == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    # The coarse collision hull contains the whole mesh and hardly more.
    hull = convex_hull(b)
    assert (Delaunay(hull.points).find_simplex(b.vertices * (1 - 1e-9)) >= 0).all()
    assert np.linalg.norm(hull.points[:, :2], axis=1).max() < 18.0 * 1.025
    # Each rest plane supports the mesh: every vertex on or above it.
    for n, h in zip(b.rest_normals, b.rest_heights):
        assert (b.vertices @ n).max() == pytest.approx(h, abs=1e-9)


@pytest.mark.parametrize("name, shape", [("die", ""), ("metal", "nut"), ("metal", "bushing"), ("box", "")])
def test_size_scales_the_geometry_and_keeps_the_print(name: str, shape: str) -> None:
    m, big = make_object(name, shape), make_object(name, shape, size=1.5)
    assert np.allclose(big.vertices, 1.5 * m.vertices) and np.allclose(big.rest_heights, 1.5 * m.rest_heights)
    assert big.diameter == pytest.approx(1.5 * m.diameter)
    assert (m.texture is None and big.texture is None) or np.array_equal(m.texture, big.texture)
    for T, Tb in zip(m.symmetries_discrete, big.symmetries_discrete):
        assert np.allclose(T[:3, :3], Tb[:3, :3])
