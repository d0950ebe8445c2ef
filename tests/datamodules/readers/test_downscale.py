"""data.downscale=F: K in the pixel-centre convention, masks by the 50 % rule, GT projection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from moomins.datamodules.readers import downscale_K, downscale_scene, load_scene, read_bop_scene
from moomins.datamodules.readers.downscale import downscale_masks
from moomins.errors import ConfigError
from moomins.eval.silhouette import mesh_silhouette  # independent of the fixture's own renderer
from moomins.scene import MultiInstanceScene
from tests.data.fixtures import write_bop_scene


def test_K_maps_pixel_centres_consistently() -> None:
    K = np.array([[500.0, 2.0, 99.5], [0.0, 400.0, 74.5], [0.0, 0.0, 1.0]])
    for F in (2, 3, 4):
        low = downscale_K(K, F)
        # A 3D point projecting to full-res (x, y) must project to ((x+.5)/F-.5, (y+.5)/F-.5).
        point = np.array([0.03, -0.02, 1.0])
        full = K @ point
        full = full[:2] / full[2]
        lowp = low @ point
        np.testing.assert_allclose(lowp[:2] / lowp[2], (full + 0.5) / F - 0.5, atol=1e-12)
    # The centre of a 200x150 image stays the centre of the 100x75 one.
    np.testing.assert_allclose(downscale_K(K, 2)[:2, 2], [(100 - 1) / 2, (75 - 1) / 2])


@pytest.mark.parametrize("F", [2, 3])
def test_projection_of_gt_mesh_matches_downscaled_masks(tmp_path: Path, F: int) -> None:
    fx = write_bop_scene(tmp_path, distractors=0)  # 200x150: F=3 crops to 198x150
    scene = load_scene({"reader": "bop", "scene_dir": str(fx.scene_dir), "downscale": F})
    assert (scene.width, scene.height) == (200 // F, 150 // F)
    assert scene.J == 4
    centroid_errors = []
    for j in range(scene.J):
        # Amodal masks are exact projections (nothing else occludes them).
        projected = mesh_silhouette(scene.mesh.vertices, scene.mesh.faces, scene.K, scene.gt_R[j],
                                    scene.gt_t[j], scene.height, scene.width)
        mask = scene.amodal_masks[j]
        iou = (projected & mask).sum() / (projected | mask).sum()
        assert iou > 0.9, (j, iou)
        centroid_errors.append(np.argwhere(projected).mean(0) - np.argwhere(mask).mean(0))
    # Half a full-res pixel of K error would shift every centroid by ~0.25-0.33 px.
    assert np.abs(np.mean(centroid_errors, axis=0)).max() < 0.1


def test_wrong_K_convention_would_be_caught(tmp_path: Path) -> None:
    """The centroid check above fails for cx' = cx / F (the corner convention)."""
    fx = write_bop_scene(tmp_path, distractors=0)
    scene = read_bop_scene(fx.scene_dir)
    low = downscale_scene(scene, 2)
    wrong = low.K.copy()
    wrong[:2, 2] = scene.K[:2, 2] / 2
    errors = [np.argwhere(mesh_silhouette(low.mesh.vertices, low.mesh.faces, wrong, low.gt_R[j],
                                          low.gt_t[j], low.height, low.width)).mean(0)
              - np.argwhere(low.amodal_masks[j]).mean(0) for j in range(low.J)]
    assert np.abs(np.mean(errors, axis=0)).max() > 0.15


def test_image_is_area_averaged_and_cropped() -> None:
    H, W = 7, 9
    image = np.random.default_rng(0).uniform(size=(H, W, 1)).astype(np.float32)
    mask = np.zeros((1, H, W), bool)
    mask[0, :4, :4] = True
    scene = MultiInstanceScene(image=image, K=[[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]], visible_masks=mask)
    low = downscale_scene(scene, 2)
    assert low.image.shape == (3, 4, 1) and low.image.dtype == np.float32
    np.testing.assert_allclose(low.image[1, 2, 0], image[2:4, 4:6, 0].mean(), rtol=1e-6)
    assert any("cropped the image from 9x7 to 8x6" in n for n in low.notes)
    assert downscale_scene(scene, 1) is scene


def test_mask_rule_ties_and_invariants() -> None:
    visible = np.zeros((2, 4, 4), bool)
    visible[0, 0:2, 0:1] = True  # exactly half of block (0, 0)
    visible[1, 0:2, 1:2] = True  # the other half: a tie
    visible[0, 2:4, 2:4] = True  # a full block
    visible[1, 2, 0] = True  # a quarter: dropped
    amodal = visible.copy()
    amodal[1, 3, 0] = True  # amodal holds half of block (1, 0)
    low_v, low_a = downscale_masks(visible, amodal, 2)
    assert low_v[0, 0, 0] and not low_v[1, 0, 0]  # tie → lower index
    assert low_v[0, 1, 1] and not low_v[1, 1, 0] and low_a[1, 1, 0]
    assert (low_v.sum(0) <= 1).all() and not (low_v & ~low_a).any()


def test_instances_vanishing_at_low_resolution_are_left_out() -> None:
    visible = np.zeros((2, 8, 8), bool)
    visible[0, :4, :4] = True
    visible[1, 6, 6] = True  # one pixel: gone at F=4
    image = np.zeros((8, 8, 3), np.float32)
    scene = MultiInstanceScene(image=image, K=[[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]],
                               visible_masks=visible, mask_files=["a.png", "b.png"],
                               gt_R=np.tile(np.eye(3), (2, 1, 1)), gt_t=np.ones((2, 3)))
    low = downscale_scene(scene, 4)
    assert low.J == 1 and low.mask_files == ["a.png"] and low.gt_t.shape == (1, 3)
    assert any("b.png" in n for n in low.notes)
    for bad in (0, 2.5, True, "2"):
        with pytest.raises(ConfigError, match="data.downscale"):
            downscale_scene(scene, bad)
