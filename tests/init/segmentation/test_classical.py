"""segmenter=classical: accuracy on a generated die scene, splitting, fragments, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.errors import ConfigError, SceneError
from moomins.eval.correspondence import match_by_iou
from moomins.init.segmentation import segment
from moomins.init.segmentation.classical import ClassicalOptions, segment_classical


def _iou(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    index, iou = match_by_iou(est, gt, one_to_one=True)
    return iou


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
