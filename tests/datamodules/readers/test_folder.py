"""The folder reader: the user's photo, camera file, masks/labels/amodal, undistortion."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from moomins.datamodules.readers import load_scene, read_folder_scene
from moomins.errors import ConfigError, SceneError
from tests.data.fixtures import write_photo_folder


def test_per_instance_mask_files(tmp_path: Path) -> None:
    data = write_photo_folder(tmp_path / "f", amodal=True)
    scene = load_scene({"reader": "folder", "dir": str(data["dir"])})
    assert scene.J == 3 and scene.units == "unknown" and scene.has_masks
    np.testing.assert_allclose(scene.K, data["K"])
    np.testing.assert_array_equal(scene.visible_masks, data["visible"])
    np.testing.assert_array_equal(scene.amodal_masks, data["amodal"])
    np.testing.assert_allclose(scene.image, data["image"], atol=0.5 / 255 + 1e-6)
    assert scene.instance_ids.tolist() == [0, 1, 2]
    assert scene.mask_files == ["masks/000.png", "masks/001.png", "masks/002.png"]
    assert scene.gt_R is None and scene.mesh is None


def test_label_image_with_amodal_by_label(tmp_path: Path) -> None:
    data = write_photo_folder(tmp_path / "f", masks="labels", amodal=True)
    scene = read_folder_scene(data["dir"])
    assert scene.instance_ids.tolist() == [1, 2, 3]
    np.testing.assert_array_equal(scene.visible_masks, data["visible"])
    np.testing.assert_array_equal(scene.amodal_masks, data["amodal"])


def test_single_label_png_inside_masks_folder(tmp_path: Path) -> None:
    data = write_photo_folder(tmp_path / "f", masks="labels")
    (data["dir"] / "masks").mkdir()
    (data["dir"] / "labels.png").rename(data["dir"] / "masks" / "seg.png")
    scene = read_folder_scene(data["dir"])
    assert scene.J == 3
    np.testing.assert_array_equal(scene.visible_masks, data["visible"])


def test_no_masks_is_explicit(tmp_path: Path) -> None:
    data = write_photo_folder(tmp_path / "f", masks="none")
    scene = read_folder_scene(data["dir"])
    assert not scene.has_masks and scene.J == 0
    assert scene.visible_masks.shape == (0, 90, 120)


@pytest.mark.parametrize("camera", [
    {"fx": 300.0, "fy": 300.0, "cx": 59.5, "cy": 44.5, "units": "mm"},
    {"K": [300.0, 0, 59.5, 0, 300.0, 44.5, 0, 0, 1], "units": "mm", "width": 120, "height": 90},
    {"camera_matrix": {"rows": 3, "cols": 3, "data": [300.0, 0, 59.5, 0, 300.0, 44.5, 0, 0, 1]},
     "units": "mm"},
])
@pytest.mark.parametrize("camera_format", ["json", "yaml"])
def test_camera_file_forms(tmp_path: Path, camera: dict, camera_format: str) -> None:
    data = write_photo_folder(tmp_path / "f", camera=camera, camera_format=camera_format)
    scene = read_folder_scene(data["dir"])
    np.testing.assert_allclose(scene.K, data["K"])
    assert scene.units == "mm"


def test_distortion_undistorts_image_and_masks_with_K_unchanged(tmp_path: Path) -> None:
    width, height = 120, 90
    K = np.array([[80.0, 0, 59.5], [0, 80.0, 44.5], [0, 0, 1]])  # wide angle: visible distortion
    dist = np.array([-0.3, 0.08, 0.0, 0.0, 0.0])
    # Distort a known undistorted scene: sample the undistorted image at the undistorted
    # position of every distorted pixel centre.
    data = write_photo_folder(tmp_path / "ref", width=width, height=height)
    grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), -1).reshape(-1, 1, 2).astype(np.float64)
    undist = cv2.undistortPoints(grid, K, dist, P=K).reshape(height, width, 2).astype(np.float32)
    distorted_mask = cv2.remap(data["visible"][0].astype(np.uint8), undist[..., 0], undist[..., 1],
                               cv2.INTER_NEAREST) > 0
    folder = tmp_path / "photo"
    write_photo_folder(folder, width=width, height=height, instances=1,
                       camera={"K": K.tolist(), "dist": dist.tolist()})
    cv2.imwrite(str(folder / "masks" / "000.png"), distorted_mask.astype(np.uint8) * 255)
    plain = read_folder_scene(folder)
    assert plain.notes and "K unchanged" in plain.notes[0]
    np.testing.assert_allclose(plain.K, K)
    truth = data["visible"][0]
    iou = (plain.visible_masks[0] & truth).sum() / (plain.visible_masks[0] | truth).sum()
    raw_iou = (distorted_mask & truth).sum() / (distorted_mask | truth).sum()
    assert iou > 0.95 and raw_iou < 0.9  # undistortion restored what distortion moved


def test_folder_options(tmp_path: Path) -> None:
    data = write_photo_folder(tmp_path / "f")
    (data["dir"] / "image.png").rename(data["dir"] / "shot.png")
    with pytest.raises(SceneError, match=r"missing file .*image\.png"):
        read_folder_scene(data["dir"])
    assert load_scene({"reader": "folder", "dir": str(data["dir"]), "image": "shot.png"}).J == 3
    cv2.imwrite(str(data["dir"] / "image.png"), np.zeros((90, 120, 3), np.uint8))
    cv2.imwrite(str(data["dir"] / "image.jpg"), np.zeros((90, 120, 3), np.uint8))
    with pytest.raises(ConfigError, match="data.image="):
        read_folder_scene(data["dir"])
