"""The bop reader on tiny scenes written by tests/data/fixtures.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from moomins.datamodules.readers import load_scene, read_bop_scene
from moomins.datamodules.readers.masks import repair_gt_masks
from moomins.errors import ConfigError, SceneError
from tests.data.fixtures import write_bop_scene


def test_single_sensor_scene_matches_what_was_written(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path)
    scene = read_bop_scene(fx.scene_dir)
    assert scene.J == 4 and scene.channels == 3 and scene.units == "mm"
    np.testing.assert_array_equal(scene.instance_ids, [0, 1, 2, 3])  # distractor (obj 2) left out
    np.testing.assert_allclose(scene.K, fx.K)
    np.testing.assert_allclose(scene.gt_R, fx.R, atol=1e-12)
    np.testing.assert_allclose(scene.gt_t, fx.t)
    np.testing.assert_array_equal(scene.visible_masks, fx.visible)
    np.testing.assert_array_equal(scene.amodal_masks, fx.amodal)
    np.testing.assert_allclose(scene.image, fx.image, atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(scene.visib_fract, fx.visible.sum((1, 2)) / fx.amodal.sum((1, 2)))
    assert scene.mesh is not None and len(scene.mesh.faces) == 12
    np.testing.assert_allclose(scene.mesh.vertices, fx.mesh.vertices)  # mm, not rescaled
    assert scene.mesh.visual.kind == "vertex"  # colours survived
    assert scene.diameter == pytest.approx(np.linalg.norm([40, 30, 20]))
    assert len(scene.symmetries) == 1 and scene.symmetries[0].shape == (4, 4)
    assert scene.mask_files[2] == "mask_visib/000000_000002.png"


def test_obj_id_selects_instances_and_keeps_gt_indices(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path, distractors=1)
    scene = read_bop_scene(fx.scene_dir, obj_id=2)
    assert scene.J == 1 and scene.instance_ids.tolist() == [4]
    assert scene.mesh is None and "no model obj_000002.ply found" in scene.summary()


def test_xyz_multi_sensor_layout_grey_16_bit(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path, sensor="xyz", channels=1, bits=16)
    assert (fx.scene_dir / "gray_xyz" / "000000.png").is_file()
    scene = load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir)})  # sensor auto → xyz
    assert scene.channels == 1 and scene.image.shape == (150, 200, 1)
    np.testing.assert_allclose(scene.image, fx.image, atol=0.5 / 65535 + 1e-6)
    np.testing.assert_array_equal(scene.visible_masks, fx.visible)
    explicit = load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "sensor": "xyz"})
    np.testing.assert_array_equal(explicit.visible_masks, scene.visible_masks)
    with pytest.raises(SceneError, match=r"scene_camera\.json"):
        load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "sensor": "single"})


@pytest.mark.parametrize(("channels", "ext"), [(4, ".png"), (3, ".jpg")])
def test_rgba_and_jpeg_images(tmp_path: Path, channels: int, ext: str) -> None:
    fx = write_bop_scene(tmp_path, channels=channels, image_ext=ext)
    scene = read_bop_scene(fx.scene_dir)
    assert scene.channels == 3
    error = np.abs(scene.image - fx.image)
    if ext == ".png":
        assert error.max() <= 0.5 / 255 + 1e-6
    else:  # JPEG: chroma subsampling blurs edges, the bulk stays close
        assert error.mean() < 0.01


def test_visib_fract_min_leaves_out_instances(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path)
    fractions = fx.visible.sum((1, 2)) / fx.amodal.sum((1, 2))
    threshold = float(np.sort(fractions)[1])  # keeps three of four (the lowest strictly below)
    scene = read_bop_scene(fx.scene_dir, visib_fract_min=threshold)
    assert scene.J == 3 and (scene.visib_fract >= threshold).all()
    assert np.argmin(fractions) not in scene.instance_ids
    assert any("visib_fract <" in note for note in scene.notes)
    # Without scene_gt_info the fractions come from the masks and the same instances go.
    (fx.scene_dir / "scene_gt_info.json").unlink()
    computed = read_bop_scene(fx.scene_dir, visib_fract_min=threshold)
    np.testing.assert_array_equal(computed.instance_ids, scene.instance_ids)
    np.testing.assert_allclose(computed.visib_fract, scene.visib_fract)


def test_instances_declared_invisible_are_left_out(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path)
    info_path = fx.scene_dir / "scene_gt_info.json"
    info = json.loads(info_path.read_text())
    info["0"][1].update(visib_fract=0.0, px_count_visib=0)
    info_path.write_text(json.dumps(info))
    (fx.scene_dir / "mask_visib" / "000000_000001.png").write_bytes(b"")  # not even read
    scene = read_bop_scene(fx.scene_dir)
    assert scene.instance_ids.tolist() == [0, 2, 3]


def test_without_amodal_masks_amodal_equals_visible(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path, write_amodal=False, write_info=False)
    scene = read_bop_scene(fx.scene_dir)
    np.testing.assert_array_equal(scene.amodal_masks, scene.visible_masks)
    assert scene.visib_fract is None and any("amodal masks = visible" in n for n in scene.notes)


def test_models_search_order_and_explicit_models_dir(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path, models_at="scene")
    assert read_bop_scene(fx.scene_dir).mesh is not None  # SCENE/models
    elsewhere = tmp_path / "elsewhere"
    (fx.scene_dir / "models").rename(elsewhere)
    assert read_bop_scene(fx.scene_dir).mesh is None
    scene = read_bop_scene(fx.scene_dir, models_dir=elsewhere)
    assert scene.mesh is not None and scene.diameter > 0
    with pytest.raises(SceneError, match=r"models folder .*nowhere does not exist"):
        read_bop_scene(fx.scene_dir, models_dir=tmp_path / "nowhere")
    (elsewhere / "models_info.json").unlink()
    no_info = read_bop_scene(fx.scene_dir, models_dir=elsewhere)
    assert no_info.diameter == pytest.approx(np.linalg.norm([40, 30, 20]))  # from the mesh


def test_textured_ply_model_loads(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path)
    plyfile = pytest.importorskip("plyfile")
    import cv2

    mesh = fx.mesh
    vertex = np.array([tuple(v) + (0.25, 0.75) for v in mesh.vertices],
                      dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("texture_u", "f4"), ("texture_v", "f4")])
    face = np.array([(list(f),) for f in mesh.faces], dtype=[("vertex_indices", "i4", (3,))])
    data = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"),
                            plyfile.PlyElement.describe(face, "face")],
                           comments=["TextureFile obj_000001.png"])
    data.write(str(fx.models_dir / "obj_000001.ply"))
    cv2.imwrite(str(fx.models_dir / "obj_000001.png"), np.full((8, 8, 3), 128, np.uint8))
    scene = read_bop_scene(fx.scene_dir)
    assert len(scene.mesh.faces) == 12
    np.testing.assert_allclose(scene.mesh.vertices, mesh.vertices, atol=1e-5)


def test_overlap_repair_policy() -> None:
    visible = np.zeros((2, 6, 6), bool)
    visible[0, 1:4, 1:4] = True
    visible[1, 3:6, 3:6] = True  # shares pixel (3, 3) with instance 0
    amodal = visible.copy()
    amodal[0, 1, 1] = False  # a visible pixel outside the amodal mask
    files = ["a.png", "b.png"]
    fixed_v, fixed_a, notes = repair_gt_masks(visible, amodal, np.array([900.0, 500.0]), files, "S")
    assert fixed_a[0, 1, 1] and not fixed_v[0, 3, 3] and fixed_v[1, 3, 3]  # nearer (b) wins
    assert (fixed_v.sum(0) <= 1).all() and not (fixed_v & ~fixed_a).any() and len(notes) == 2
    fixed_v, _, _ = repair_gt_masks(visible, visible, np.array([100.0, 500.0]), files, "S")
    assert fixed_v[0, 3, 3] and not fixed_v[1, 3, 3]
    with pytest.raises(SceneError, match="no way to tell which is in front"):
        repair_gt_masks(visible, visible, None, files, "S")
    big = visible.copy()
    big[1, 1:4, 1:4] = True  # overlap of 9 pixels: not rounding
    with pytest.raises(SceneError, match=r"a\.png and b\.png overlap in 9 pixels"):
        repair_gt_masks(big, big, np.array([1.0, 2.0]), files, "S")


def test_bop_reader_repairs_a_one_pixel_overlap(tmp_path: Path) -> None:
    import cv2

    fx = write_bop_scene(tmp_path)
    # Grow instance 0's visible mask by one pixel into the neighbouring instance 1 (t_z larger).
    touching = np.argwhere(fx.visible[1] & np.roll(fx.visible[0], 1, axis=1))
    assert len(touching)
    v, u = touching[0]
    path = fx.scene_dir / "mask_visib" / "000000_000000.png"
    mask = fx.visible[0].copy()
    mask[v, u] = True
    cv2.imwrite(str(path), mask.astype(np.uint8) * 255)
    scene = read_bop_scene(fx.scene_dir)
    assert scene.visible_masks[0, v, u] and not scene.visible_masks[1, v, u]  # t_z 0 < t_z 1
    assert any("nearest the camera" in n for n in scene.notes)
    assert scene.amodal_masks[0, v, u]


def test_config_keys_and_errors(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path, image_id=3)
    scene = load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "image_id": 3, "obj_id": 1,
                        "sensor": "auto", "visib_fract_min": 0.0, "models_dir": None, "masks": "gt"})
    assert scene.J == 4
    # a plain dict goes through the schema too: an unknown key is named with the known ones
    with pytest.raises(ConfigError, match=r"'data\.unrelated_key'.*'visib_fract_min'"):
        load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "unrelated_key": 5})
    with pytest.raises(ConfigError, match="data.masks"):
        load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "masks": "sam3"})
    with pytest.raises(ConfigError, match="data.scene_dir is required"):
        load_scene({"reader": "bop", "scene_dir": "???"})
    with pytest.raises(ConfigError, match="data.image_id must be"):
        load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "image_id": "x"})
    with pytest.raises(ConfigError, match=r"data.image_id must be >= 0, got -1"):
        load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "image_id": -1})
    with pytest.raises(ConfigError, match=r"data.visib_fract_min must lie in \[0.0, 1.0\]"):
        load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "visib_fract_min": 2.0})
    with pytest.raises(ConfigError, match="data.scene_dir must be a non-empty string"):
        load_scene({"reader": "bop", "scene_dir": ""})
    with pytest.raises(SceneError, match=r"scene_camera\.json has no entry for image 0 \(images: 3\)"):
        load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "image_id": 0})
