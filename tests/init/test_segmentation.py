"""Segmenters: classical accuracy on a generated die scene, splitting, fragments, gt, sam3."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.errors import BackendUnavailableError, ConfigError, SceneError
from moomins.eval.correspondence import match_by_iou
from moomins.init.classical import ClassicalOptions, segment_classical
from moomins.init.segmentation import make_disjoint, segment
from moomins.registry import SEGMENTERS
from moomins.scene import MultiInstanceScene


def _iou(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    index, iou = match_by_iou(est, gt, one_to_one=True)
    return iou


def test_every_segmenter_is_registered() -> None:
    assert {"gt", "files", "classical", "sam3"} <= set(SEGMENTERS.names())


def test_classical_segments_the_die_scene_with_mean_iou_above_0_9(die_scene) -> None:
    out, report = segment(die_scene, {"name": "classical"})
    iou = _iou(out.visible_masks, die_scene.visible_masks)
    assert abs(out.J - die_scene.J) <= 1, report
    assert iou.mean() >= 0.9, (iou.mean(), np.sort(iou)[:5])
    # Instance ids: 0..J-1 in raster order of the centroids; GT poses dropped; amodal = visible.
    assert np.array_equal(out.instance_ids, np.arange(out.J))
    centres = [np.argwhere(m).mean(axis=0) for m in out.visible_masks]
    assert all(a[0] <= b[0] for a, b in zip(centres, centres[1:]))
    assert out.gt_R is None and np.array_equal(out.amodal_masks, out.visible_masks)
    assert "segmenter=classical" in out.notes[-1]


def _disc_image(centres: list[tuple[int, int]], radius: int, size: tuple[int, int] = (120, 160)):
    H, W = size
    rng = np.random.default_rng(0)
    image = np.full((H, W, 3), (0.55, 0.5, 0.45), np.float32) + rng.normal(0, 0.01, (H, W, 3)).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    truth = []
    for k, (cy, cx) in enumerate(centres):
        disc = (yy - cy) ** 2 + (xx - cx) ** 2 <= radius ** 2
        image[disc] = [(0.9, 0.1, 0.1), (0.1, 0.2, 0.9), (0.1, 0.8, 0.2)][k % 3]
        truth.append(disc)
    return np.clip(image, 0, 1), np.stack(truth)


def test_classical_splits_touching_instances_with_the_watershed() -> None:
    # Two discs of one colour overlapping slightly, and one apart.
    image, truth = _disc_image([(60, 50), (60, 85), (30, 130)], 18)
    image[truth[1]] = image[truth[0]][0]  # the touching pair has the same colour
    result = segment_classical(image, ClassicalOptions())
    assert len(result.masks) == 3 and result.report["split"] >= 1
    assert _iou(result.masks, truth[[2]]).max() > 0.9


def test_classical_rejects_and_reports_fragments() -> None:
    image, truth = _disc_image([(60, 50), (60, 110)], 15)
    image[10:13, 10:13] = (0.1, 0.9, 0.9)  # a speck
    result = segment_classical(image, ClassicalOptions())
    assert len(result.masks) == 2
    speck = [f for f in result.report["fragments"] if f["area"] == 9]
    assert len(speck) == 1 and np.allclose(speck[0]["centre"], [11, 11])


def test_classical_on_a_blank_image_says_what_to_do() -> None:
    image = np.full((60, 80, 3), 0.5, np.float32)
    with pytest.raises(SceneError, match="segmenter=files"):
        segment_classical(image)


def test_classical_rejects_unknown_options() -> None:
    with pytest.raises(ConfigError, match="treshold"):
        ClassicalOptions.from_config({"name": "classical", "treshold": 3})


def test_gt_keeps_the_scene_and_needs_masks(die_scene) -> None:
    out, report = segment(die_scene, {"name": "gt"})
    assert out is die_scene and report["instances"] == die_scene.J
    bare = MultiInstanceScene(image=die_scene.image, K=die_scene.K,
                              visible_masks=np.zeros((0,) + die_scene.visible_masks.shape[1:], bool),
                              has_masks=False)
    with pytest.raises(ConfigError, match="segmenter=classical"):
        segment(bare, {"name": "gt"})


def test_sam3_without_package_or_checkpoint_names_the_alternatives(tmp_path) -> None:
    scene_like = MultiInstanceScene(image=np.zeros((20, 20, 3), np.float32), K=np.diag([10.0, 10.0, 1.0]),
                                    visible_masks=np.zeros((0, 20, 20), bool), has_masks=False)
    with pytest.raises(ConfigError, match="segmenter=classical"):
        segment(scene_like, {"name": "sam3", "prompt": "a die", "checkpoint": None})
    checkpoint = tmp_path / "sam3.pt"
    checkpoint.write_bytes(b"0")
    with pytest.raises(BackendUnavailableError, match="segmenter=classical"):
        segment(scene_like, {"name": "sam3", "prompt": "a die", "checkpoint": str(checkpoint)})


def test_make_disjoint_gives_shared_pixels_to_the_smaller_or_higher_priority_mask() -> None:
    masks = np.zeros((2, 4, 4), bool)
    masks[0, :, :3] = True
    masks[1, :, 2:] = True
    out, moved = make_disjoint(masks)
    assert moved == 4 and not (out[0] & out[1]).any() and out[1][:, 2].all()
    out, _ = make_disjoint(masks, priority=np.array([2.0, 1.0]))
    assert out[0][:, 2].all()
