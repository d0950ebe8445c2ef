"""The written ground truth agrees with K and the GT poses (camera axes, half pixels, depth)."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.eval.silhouette import mesh_depth, mesh_silhouette

OBJECTS = ["die", "metal", "box", "bushing"]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("name", OBJECTS)
def test_projected_gt_mesh_matches_every_amodal_mask(small_scenes, name: str) -> None:
    s = small_scenes[name]
    H, W = s.depth.shape
    assert len(s.R) >= 6
    for j in range(len(s.R)):
        proj = mesh_silhouette(s.vertices, s.faces, s.K, s.R[j], s.t[j], H, W)
        assert proj.sum() > 100, "instances are too small for the test to see half a pixel"
        iou = _iou(proj, s.amodal[j])
        assert iou > 0.95, f"{name} instance {j}: IoU {iou:.3f}"
        # Both sides sample pixel centres, so they agree up to float32 ties on edges; a
        # half-pixel error in one axis changes ~1/2 perimeter (> 30 px) of pixels.
        assert (proj ^ s.amodal[j]).sum() <= 3, f"{name} instance {j}: {(proj ^ s.amodal[j]).sum()} px differ"


@pytest.mark.parametrize("name", OBJECTS)
def test_visible_masks_are_disjoint_parts_of_the_amodal_ones(small_scenes, name: str) -> None:
    s = small_scenes[name]
    assert not (s.visible & ~s.amodal).any()
    assert s.visible.sum(0).max() <= 1
    for j, inf in enumerate(s.info):
        assert inf["px_count_all"] == s.amodal[j].sum()
        assert inf["px_count_visib"] == s.visible[j].sum()
        x, y, w, h = inf["bbox_obj"]
        ys, xs = np.nonzero(s.amodal[j])
        assert (x, y, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)


def test_die_and_box_do_not_overlap_and_metal_instances_occlude_each_other(small_scenes) -> None:
    for name in ("die", "box"):
        s = small_scenes[name]
        assert np.array_equal(s.visible, s.amodal), name
    for name in ("metal", "bushing"):
        fr = np.array([i["visib_fract"] for i in small_scenes[name].info])
        assert (fr < 0.9).sum() >= 2, f"the {name} pile hardly occludes: {fr}"


@pytest.mark.parametrize("name", OBJECTS)
def test_depth_is_z_in_mm_matching_the_mesh_inside_visible_masks(small_scenes, name: str) -> None:
    s = small_scenes[name]
    H, W = s.depth.shape
    depth = s.depth.astype(np.float64) * s.depth_scale
    for j in range(len(s.R)):
        m = s.visible[j]
        if not m.any():
            continue
        ref = mesh_depth(s.vertices, s.faces, s.K, s.R[j], s.t[j], H, W)
        err = np.abs(depth[m] - ref[m])
        # 0.05 mm quantisation plus float32 geometry; a ray length instead of z would be off
        # by ~z (1/cos - 1), i.e. up to several mm at the image corners.
        assert np.quantile(err, 0.99) < 0.15 and err.max() < 1.0, f"{name} {j}: {err.max():.3f}"
    # The floor is in the depth image too, and nothing is left empty.
    assert (s.depth > 0).all()


@pytest.mark.parametrize("name", OBJECTS)
def test_model_and_models_info(small_scenes, name: str) -> None:
    s = small_scenes[name]
    v = s.vertices
    d = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1)).max()
    mi = s.models_info
    assert mi["diameter"] == pytest.approx(d, rel=1e-5)
    assert mi["size_x"] == pytest.approx(np.ptp(v[:, 0]), rel=1e-5)
    assert mi["min_z"] == pytest.approx(v[:, 2].min(), abs=1e-4)
    assert 35 < d < 80  # mm
    rotation_about_z = [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert mi["symmetries_continuous"] == (rotation_about_z if name == "bushing" else [])
    assert len(mi["symmetries_discrete"]) == (11 if name == "metal" else 0)
    if name in ("die", "box"):
        header = (s.path / "models" / "obj_000001.ply").read_bytes()[:2000]
        assert b"comment TextureFile obj_000001.png" in header
        assert (s.path / "models" / "obj_000001.png").is_file()
