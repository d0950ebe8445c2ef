"""Lateral translation correction from the masks (moomins/init/priors/mask_centring.py)."""

from pathlib import Path

import numpy as np

from moomins.datamodules.readers import load_scene
from moomins.init.priors.mask_centring import centre_translations_on_masks, mask_centroids, touching_other_instances
from tests.conftest import compose_config


def test_mask_centroids_follow_the_pixel_centre_convention() -> None:
    masks = np.zeros((2, 6, 8), dtype=bool)
    masks[0, 1:4, 2:5] = True  # pixels x 2..4, y 1..3
    assert np.allclose(mask_centroids(masks)[0], (3.0, 2.0))
    assert np.isnan(mask_centroids(masks)[1]).all()


def test_touching_instances_are_found() -> None:
    visible = np.zeros((3, 10, 10), dtype=bool)
    visible[0, 2:4, 2:4] = True
    visible[1, 2:4, 4:6] = True  # shares an edge with 0
    visible[2, 8:10, 8:10] = True
    assert touching_other_instances(visible).tolist() == [True, True, False]


def _lateral_and_depth_errors(t: np.ndarray, gt_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per instance: the error across the line of sight of the GT centre, and along it."""
    d = t - gt_t
    ray = gt_t / np.linalg.norm(gt_t, axis=1, keepdims=True)
    along = (d * ray).sum(1)
    return np.linalg.norm(d - along[:, None] * ray, axis=1), np.abs(along)


def test_centring_removes_the_lateral_error_of_noisy_gt_translations(tiny_die_scene_dir: Path) -> None:
    """GT rotations, translations 30 mm off in random directions (more than a die): on the real
    rendered masks, the lateral error drops to a fraction of a millimetre and the depth error stays."""
    scene = load_scene(compose_config(["data=bop", f"data.scene_dir={tiny_die_scene_dir}"]).data)
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(scene.J, 3))
    noisy = scene.gt_t + 30.0 * noise / np.linalg.norm(noise, axis=1, keepdims=True)
    result = centre_translations_on_masks(scene.gt_R, noisy, scene.K, np.zeros(3), scene.visible_masks,
                                          scene.amodal_masks)
    assert result.used.all()
    before, depth_before = _lateral_and_depth_errors(noisy, scene.gt_t)
    after, depth_after = _lateral_and_depth_errors(result.t, scene.gt_t)
    assert before.min() > 5.0 and after.max() < 1.0, (before, after)
    # moving at constant depth changes the error along the ray only by the lateral move's tilt
    assert np.allclose(result.t[:, 2], noisy[:, 2])
    assert np.all(result.shift_px > 0)


def test_visible_masks_alone_leave_touching_instances_as_they_are() -> None:
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    visible = np.zeros((2, 48, 64), dtype=bool)
    visible[0, 10:20, 10:20] = True
    visible[1, 10:20, 20:30] = True
    R = np.repeat(np.eye(3)[None], 2, 0)
    t = np.array([[0.0, 0.0, 500.0], [10.0, 0.0, 500.0]])
    result = centre_translations_on_masks(R, t, K, np.zeros(3), visible, None)
    assert not result.used.any() and np.array_equal(result.t, t)
