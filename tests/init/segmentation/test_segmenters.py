"""segment() and the registered segmenters: gt, sam3 without weights, the disjoint masks."""

from __future__ import annotations

import numpy as np
import pytest
from omegaconf import OmegaConf

from moomins.errors import BackendUnavailableError, ConfigError
from moomins.init.segmentation import segment
from moomins.init.segmentation.segmenters import make_disjoint
from moomins.registry import SEGMENTERS
from moomins.scene import MultiInstanceScene


def test_every_segmenter_is_registered() -> None:
    assert {"gt", "files", "classical", "sam3"} <= set(SEGMENTERS.names())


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


def test_segment_reads_an_omegaconf_node_and_names_the_group_of_a_wrong_one(die_scene) -> None:
    out, report = segment(die_scene, OmegaConf.create({"name": "gt"}))
    assert out is die_scene and report["name"] == "gt"
    with pytest.raises(ConfigError, match="the segmenter config must be a mapping"):
        segment(die_scene, "gt")
