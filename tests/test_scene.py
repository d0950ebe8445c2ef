"""MultiInstanceScene: construction defaults, validation messages, select/with_masks, summary."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from moomins.errors import SceneError
from moomins.scene import MultiInstanceScene

H, W = 12, 16


def _scene(**overrides) -> MultiInstanceScene:
    visible = np.zeros((2, H, W), dtype=bool)
    visible[0, 2:5, 2:6] = True
    visible[1, 6:10, 8:14] = True
    amodal = visible.copy()
    amodal[0, 5, 2:6] = True
    fields = dict(
        image=np.full((H, W, 3), 0.5, dtype=np.float32),
        K=[[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]],
        visible_masks=visible,
        amodal_masks=amodal,
        source="/data/scene_a",
        mask_files=["a.png", "b.png"],
    )
    fields.update(overrides)
    return MultiInstanceScene(**fields)


def test_defaults_and_properties() -> None:
    scene = _scene(amodal_masks=None)
    assert (scene.J, scene.height, scene.width, scene.channels) == (2, H, W, 3)
    assert scene.K.dtype == np.float64
    np.testing.assert_array_equal(scene.amodal_masks, scene.visible_masks)
    assert scene.amodal_masks is not scene.visible_masks  # a copy, not an alias
    np.testing.assert_array_equal(scene.instance_ids, [0, 1])
    assert not scene.has_gt_poses


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ({"image": np.zeros((H, W, 3), np.float64)}, "float32"),
        ({"image": np.zeros((H, W, 2), np.float32)}, "C = 1 or 3"),
        ({"image": np.full((H, W, 1), 1.5, np.float32)}, "[0, 1]"),
        ({"K": [[-5.0, 0, 7.5], [0, 20, 5.5], [0, 0, 1]]}, "focal lengths"),
        ({"K": [[20.0, 0, 70.0], [0, 20, 5.5], [0, 0, 1]]}, "principal point"),
        ({"K": [[20.0, 0, 7.5], [0, 20, 5.5], [0, 0, 2]]}, "[0, 0, 1]"),
        ({"K": [[np.nan, 0, 7.5], [0, 20, 5.5], [0, 0, 1]]}, "finite"),
        ({"visible_masks": np.zeros((2, H, W), np.uint8)}, "bool"),
        ({"visible_masks": np.ones((2, H + 1, W), bool), "amodal_masks": None}, "image's size"),
        ({"amodal_masks": np.ones((3, H, W), bool)}, "amodal masks"),
        ({"instance_ids": np.array([4, 4])}, "unique"),
        ({"visib_fract": np.array([0.5, 1.5])}, "visib_fract"),
        ({"gt_R": np.tile(np.eye(3), (2, 1, 1))}, "both rotations and translations"),
        ({"gt_R": np.stack([np.eye(3), 2 * np.eye(3)]), "gt_t": np.zeros((2, 3))}, "rotation of b.png"),
        ({"diameter": -1.0}, "diameter"),
    ],
)
def test_invalid_fields_raise_scene_error_naming_the_source(overrides, expected) -> None:
    with pytest.raises(SceneError) as info:
        _scene(**overrides)
    assert "/data/scene_a" in str(info.value)
    assert expected in str(info.value)


def test_empty_mask_names_the_file_and_the_fix() -> None:
    visible = _scene().visible_masks.copy()
    visible[1] = False
    with pytest.raises(SceneError, match=r"mask b\.png is empty: remove it"):
        _scene(visible_masks=visible, amodal_masks=None)


def test_visible_outside_amodal_is_rejected() -> None:
    amodal = _scene().amodal_masks.copy()
    amodal[0, 2, 2] = False
    with pytest.raises(SceneError, match=r"visible mask a\.png has 1 pixels outside its amodal"):
        _scene(amodal_masks=amodal)


def test_overlapping_visible_masks_name_both_files() -> None:
    visible = _scene().visible_masks.copy()
    visible[1, 4, 4] = True
    with pytest.raises(SceneError, match=r"a\.png and b\.png overlap \(1 pixels.*x=4, y=4"):
        _scene(visible_masks=visible, amodal_masks=None)


def test_zero_instances_only_without_masks() -> None:
    empty = np.zeros((0, H, W), bool)
    with pytest.raises(SceneError, match="no instance"):
        _scene(visible_masks=empty, amodal_masks=None, mask_files=None)
    scene = _scene(visible_masks=empty, amodal_masks=None, mask_files=None, has_masks=False)
    assert scene.J == 0 and "none yet" in scene.summary()
    with pytest.raises(SceneError, match="has_masks=False"):
        _scene(has_masks=False)
    filled = scene.with_masks(_scene().visible_masks)
    assert filled.has_masks and filled.J == 2


def test_select_keeps_fields_aligned_and_replace_revalidates() -> None:
    R = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0])])
    scene = _scene(gt_R=R, gt_t=np.array([[0, 0, 1.0], [0, 0, 2.0]]), visib_fract=[0.9, 0.4],
                   instance_ids=np.array([3, 7]))
    one = scene.select([1])
    assert one.J == 1 and one.mask_files == ["b.png"]
    np.testing.assert_array_equal(one.instance_ids, [7])
    np.testing.assert_array_equal(one.gt_R[0], R[1])
    np.testing.assert_array_equal(one.visible_masks[0], scene.visible_masks[1])
    assert scene.select(np.array([True, False])).instance_ids.tolist() == [3]
    with pytest.raises(SceneError):
        dataclasses.replace(scene, K=np.zeros((3, 3)))


def test_summary_reports_the_essentials() -> None:
    scene = _scene(visib_fract=[0.25, 0.75], units="mm", notes=["no model found"], name="demo")
    text = scene.summary()
    for expected in ("demo", "/data/scene_a", "16x12", "3 channels", "instances 2",
                     "min 0.250 / median 0.500 / max 0.750", "units     mm", "GT poses  no",
                     "GT mesh   no", "no model found"):
        assert expected in text
    assert len(text.splitlines()) < 25
    grey = _scene(image=np.zeros((H, W, 1), np.float32))
    assert "1 channel (grey)" in grey.summary()
