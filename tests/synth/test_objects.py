"""The synthetic objects (closed, outward, right size, exact symmetries) and their layouts."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from moomins.synth import generate_scene
from moomins.synth.layout import _Hull, _hulls_intersect, convex_hull, floor_frame, intrinsics, place_pile
from moomins.synth.objects import make_box, make_die, make_nut, make_object


@pytest.mark.parametrize("name, shape", [("die", ""), ("metal", "nut"), ("metal", "bushing"), ("box", "")])
def test_meshes_are_closed_outward_and_centred(name: str, shape: str) -> None:
    m = make_object(name, shape)
    tm = trimesh.Trimesh(m.vertices, m.faces, process=True)  # merges the duplicated vertices
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0  # outward
    assert np.allclose((m.vertices.min(0) + m.vertices.max(0)) / 2, 0, atol=1e-9)
    # Stored normals agree with the faces they belong to.
    fn = np.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]],
                  m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    assert (np.einsum("fi,fi->f", fn, m.normals[m.faces[:, 0]]) > 0.6).all()
    if m.uv is not None:
        assert m.uv.min() >= 0 and m.uv.max() <= 1


def test_sizes() -> None:
    die = make_die()
    a = np.linalg.norm(die.vertices[die.faces[0, 0]] - die.vertices[die.faces[0, 1]])
    assert die.diameter == pytest.approx(40.0)
    vol = trimesh.Trimesh(die.vertices, die.faces, process=True).volume
    edge = 40.0 / (np.sqrt(3) * (1 + np.sqrt(5)) / 2)  # circumradius = a sqrt(3) (1 + sqrt 5) / 4
    assert vol == pytest.approx((15 + 7 * np.sqrt(5)) / 4 * edge**3, rel=1e-9)
    assert a > 0
    box = make_box()
    assert np.allclose(np.ptp(box.vertices, axis=0), [60, 40, 15])
    nut = make_nut()
    assert np.ptp(nut.vertices[:, 1]) == pytest.approx(36.0)  # across flats
    assert np.ptp(nut.vertices[:, 2]) == pytest.approx(19.0)


def test_nut_symmetries_are_exact_and_complete() -> None:
    nut = make_nut()
    syms = nut.symmetries_discrete
    assert len(syms) == 11  # D6 without the identity
    tree_pts = nut.vertices
    for T in syms:
        R = T[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(T[:3, 3], 0) and np.allclose(T[3], [0, 0, 0, 1])
        moved = tree_pts @ R.T
        d = np.sqrt(((moved[:, None] - tree_pts[None]) ** 2).sum(-1)).min(1)
        assert d.max() < 1e-9
    flat = {tuple(np.round(T, 9).ravel()) for T in syms}
    assert len(flat) == 11 and tuple(np.eye(4).ravel()) not in flat
    # A rotation outside D6 is not a symmetry.
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    moved = tree_pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    assert np.sqrt(((moved[:, None] - tree_pts[None]) ** 2).sum(-1)).min(1).max() > 1.0


def test_die_faces_are_distinct_and_sharp() -> None:
    die = make_die()
    tiles = die.texture.reshape(3, 256, 4, 256, 3).transpose(0, 2, 1, 3, 4).reshape(12, 256, 256, 3)
    diff = np.abs(tiles[:, None].astype(float) - tiles[None].astype(float)).mean((2, 3, 4))
    assert diff[~np.eye(12, dtype=bool)].min() > 20
    sift = cv2.SIFT_create()
    for t in tiles:
        assert len(sift.detect(cv2.cvtColor(t, cv2.COLOR_RGB2GRAY), None)) > 40


def test_sift_finds_many_keypoints_on_rendered_dice(tmp_path: Path) -> None:
    out = generate_scene("die", 6, 640, 480, 1, tmp_path / "d", spp=4, max_depth=2, variant="scalar_rgb")
    img = cv2.imread(str(out / "rgb" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    masks = np.stack([cv2.imread(str(out / "mask_visib" / f"000000_{j:06d}.png"), 0) > 0 for j in range(6)])
    kp = cv2.SIFT_create().detect(img, None)
    on = sum(masks.any(0)[int(round(k.pt[1])), int(round(k.pt[0]))] for k in kp)
    assert on / 6 > 25, on


def _cube(h: float) -> _Hull:
    p = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)], float)
    return _Hull(p, np.eye(3), np.eye(3))


def test_separating_axis_test_catches_edge_on_edge_contacts() -> None:
    cube = _cube(1.0)
    I, z = np.eye(3), np.zeros(3)
    assert _hulls_intersect(cube, I, z, I, np.array([1.9, 0, 0]), 0.0)
    assert not _hulls_intersect(cube, I, z, I, np.array([2.1, 0, 0]), 0.0)
    assert _hulls_intersect(cube, I, z, I, np.array([2.1, 0, 0]), 0.2)  # clearance
    # Two cubes turned 45 degrees about crossing axes, placed edge to edge along z: only the
    # edge x edge axis separates them.
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    Ra = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    Rb = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    gap = 2 * np.sqrt(2)
    assert not _hulls_intersect(cube, Ra, z, Rb, np.array([0, 0, gap + 0.05]), 0.0)
    assert _hulls_intersect(cube, Ra, z, Rb, np.array([0, 0, gap - 0.05]), 0.0)


def test_pile_instances_do_not_interpenetrate_and_rest_on_something() -> None:
    nut = make_nut()
    K = intrinsics(320, 240, 750.0)
    floor = floor_frame(600.0, 0.0)
    rng = np.random.default_rng(0)
    poses = place_pile(nut, 15, K, 320, 240, floor, rng, pile_radius=45.0, max_tilt_deg=35.0, margin_px=1)
    hull = convex_hull(nut)
    pts = [hull.points @ R.T + t for R, t in poses]
    for i in range(len(poses)):
        tri = Delaunay(pts[i])
        centre = pts[i].mean(0)
        for j in range(len(poses)):
            if i != j:  # no vertex of one hull inside another (shrunk by 1 % against round-off)
                assert (tri.find_simplex(centre + (pts[j] - centre) / 0.99) < 0).all()
        # Height above the floor (floor z = 0 in its frame): at the floor or on a neighbour.
        h = ((pts[i] - floor.t) @ floor.R)[:, 2]
        assert h.min() > 0
        touching_floor = h.min() < 0.01 * nut.radius + 1e-6
        touching_other = any(
            np.linalg.norm(poses[i][1] - poses[j][1]) < 2 * nut.radius for j in range(len(poses)) if j != i
        )
        assert touching_floor or touching_other
    assert sum(((p - floor.t) @ floor.R)[:, 2].min() > 1.0 for p in pts) >= 3  # it is a pile


def test_box_lies_flat_mostly_face_up_some_upside_down(tmp_path: Path) -> None:
    out = generate_scene("box", 10, 320, 240, 0, tmp_path / "b", spp=1, max_depth=1, flip=0.5, side=0.0,
                         variant="scalar_rgb")
    gt = json.loads((out / "scene_gt.json").read_text())["0"]
    z_cam = np.array([np.array(g["cam_R_m2c"]).reshape(3, 3)[:, 2] for g in gt])  # box z in camera
    floor_up = np.array([0.0, 0.0, -1.0])
    c = z_cam @ floor_up
    assert np.allclose(np.abs(c), 1.0, atol=1e-9)  # flat
    assert 0 < (c < 0).sum() < 10  # some upside down, some not
