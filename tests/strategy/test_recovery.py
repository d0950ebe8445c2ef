"""The pose recovery: crop cameras, the rotation grid, and real renders of a turned instance that
the search must turn back."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from moomins.build import build_system
from moomins.configs.callbacks import RecoveryConfig
from moomins.datamodules.readers import load_scene
from moomins.errors import ConfigError
from moomins.geometry import axis_angle_to_matrix, matrix_to_rotation_6d, rotation_angle_deg
from moomins.registry import INITIALISERS
from moomins.strategy.recovery import PoseRecovery, crop_error, instance_crop, rotation_grid
from tests.conftest import compose_config


def test_crop_camera_maps_pixel_centres_as_the_resampling_does() -> None:
    K = np.array([[500.0, 0.0, 80.0], [0.0, 480.0, 60.0], [0.0, 0.0, 1.0]])
    visible = np.zeros((2, 120, 160), bool)
    visible[0, 30:70, 40:120] = True  # 80 x 40 px, resampled to 40 x 20 (x 0.5) with crop_px 40
    visible[1, 80:90, 10:20] = True
    crop = instance_crop(np.ones((120, 160, 3)), visible, 0, K, margin_rel=0.0, max_side=40)
    assert (crop.width, crop.height) == (40, 20)
    point = np.array([12.0, -7.0, 300.0])
    u, v = (K @ point)[:2] / point[2]
    u_crop, v_crop = (crop.K.double().numpy() @ point)[:2] / point[2]
    # original pixel centre u sits inside crop pixel (u - 40) / 2: centres 40.5 -> 0.0 + 0.25 ...
    assert u_crop == pytest.approx(0.5 * (u - 40 + 0.5) - 0.5, abs=1e-4)
    assert v_crop == pytest.approx(0.5 * (v - 30 + 0.5) - 0.5, abs=1e-4)
    assert float(crop.mask.min()) == pytest.approx(1.0) and bool(crop.counted.all())


def test_crop_error_counts_only_pixels_outside_other_instances() -> None:
    visible = np.zeros((2, 10, 10), bool)
    visible[0, 2:6, 2:6] = True
    visible[1, 6:8, 2:6] = True
    image = np.full((10, 10, 3), 0.5)
    crop = instance_crop(image, visible, 0, np.eye(3), margin_rel=0.5, max_side=100)
    c_pre, alpha = torch.zeros(crop.height, crop.width, 3), torch.zeros(crop.height, crop.width, 1)
    counted = crop.counted.numpy()
    own = crop.mask.numpy()
    expected = ((0.5 * own + own)[counted]).mean()  # colour L1 0.5 and |alpha - M| 1 on the mask, 0 elsewhere
    assert crop_error(c_pre, alpha, crop, 1.0) == pytest.approx(expected, rel=1e-6)
    assert not counted.all()  # instance 1's pixels inside the crop are left out


def test_rotation_grid_is_proper_and_turns_each_direction_to_the_camera() -> None:
    grid = rotation_grid(10, 4)
    assert grid.shape == (40, 3, 3)
    eye = torch.eye(3).expand(40, 3, 3)
    assert torch.allclose(grid @ grid.transpose(1, 2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(grid), torch.ones(40), atol=1e-5)
    # the in-plane turns of one view keep its direction on the optical axis (all map it to -z)
    from moomins.geometry import fibonacci_sphere
    d = fibonacci_sphere(10, 0.5)[3]
    for k in range(4):
        assert torch.allclose(grid[12 + k] @ d, torch.tensor([0.0, 0.0, -1.0]), atol=1e-5)
    with pytest.raises(ConfigError, match="accept"):
        PoseRecovery(RecoveryConfig(accept=1.5), np.zeros((4, 4, 3)), np.zeros((1, 4, 4), bool), np.eye(3))


def _paint_a_box(system) -> None:  # noqa: ANN001
    """Make the canonical object a box of three different side lengths with six differently coloured
    faces, opaque: no rotation of it looks like another (a sphere would look the same in any)."""
    params = system.surfels.params
    n = params["means"].shape[0]
    r = system.surfels.radius()
    half = torch.tensor([1.0, 0.6, 0.35]) * r
    generator = torch.Generator().manual_seed(0)
    face = torch.arange(n) % 6
    axis, sign = face // 2, (face % 2) * 2 - 1
    points = (torch.rand(n, 3, generator=generator) * 2 - 1) * half
    points[torch.arange(n), axis] = sign.float() * half[axis]
    s45 = math.sqrt(0.5)
    normal_to_quat = {(2, 1): [1, 0, 0, 0], (2, -1): [0, 1, 0, 0], (0, 1): [s45, 0, s45, 0],
                      (0, -1): [s45, 0, -s45, 0], (1, 1): [s45, -s45, 0, 0], (1, -1): [s45, s45, 0, 0]}
    quats = torch.tensor([normal_to_quat[(int(a), int(b))] for a, b in zip(axis, sign)], dtype=torch.float32)
    colours = torch.tensor([[0.9, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.2, 0.9], [0.9, 0.9, 0.1], [0.8, 0.2, 0.8],
                            [0.1, 0.8, 0.8]])
    with torch.no_grad():
        params["means"].copy_(points)
        params["quats"].copy_(quats)
        params["log_scales"].fill_(math.log(float(half.max()) * 0.12))
        params["opacity_logits"].fill_(4.0)
        # a colour ramp across every face, so that no turn of a face (about its normal) looks the same
        ramp = 0.35 * (points / half).clamp(-1, 1)
        params["albedo"].copy_((colours[face] * 0.6 + 0.2 + ramp[:, [1, 2, 0]])[:, : params["albedo"].shape[1]])


def _self_rendered_scene(system) -> tuple[torch.Tensor, np.ndarray]:  # noqa: ANN001
    """The system's own render of all instances and each instance's visible mask (nearest surface)."""
    J = system.poses.J
    with torch.no_grad():
        image, _ = system.check_render(torch.arange(J), 0)
        alphas, depths = [], []
        for j in range(J):
            _, alone = system.check_render(torch.tensor([j]), 0)
            alphas.append(alone.alpha[..., 0] > 0.5)
            depths.append(torch.where(alphas[-1], alone.depth[..., 0], torch.full_like(alone.depth[..., 0], 1e9)))
        nearest = torch.stack(depths).argmin(0)
    return image, torch.stack([alphas[j] & (nearest == j) for j in range(J)]).numpy()


def test_search_turns_a_turned_instance_back_on_real_renders(tiny_die_scene_dir: Path) -> None:
    """The photo and masks are the system's own renders of a box-shaped object at the GT poses;
    instance 0 is turned by 120 degrees, far outside what gradients bring back: the search must find
    its rotation again and replace it, and leave a correct instance as it is."""
    cfg = compose_config(["data=bop", f"data.scene_dir={tiny_die_scene_dir}", "init=gt_noise", "init.rot_deg=0",
                          "init.trans=0", "rasterizer=cpu", "model.surfels.count=1200", "trainer.max_steps=10"])
    scene = load_scene(cfg.data)
    system = build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
    _paint_a_box(system)
    image, visible = _self_rendered_scene(system)
    system.recovery = PoseRecovery(RecoveryConfig(coarse_surfels=600), image.numpy(), visible, scene.K)
    optimizer = torch.optim.Adam(system.parameter_groups())
    system.optimizer_torch = lambda: optimizer
    R_true = system.poses.matrices()[0].detach().clone()
    turn = axis_angle_to_matrix(torch.tensor([1.0, 1.0, 0.0]) / math.sqrt(2.0) * math.radians(120.0))
    with torch.no_grad():
        system.poses.rot6d[0] = matrix_to_rotation_6d(turn @ R_true[0])
    assert system.recover_instance(0, 5)
    R_after = system.poses.matrices()[0].detach()
    assert float(rotation_angle_deg(R_after[1:2].transpose(1, 2) @ R_true[1:2])) < 1e-4  # others untouched
    error = float(rotation_angle_deg((R_after[0].T @ R_true[0])[None]))
    assert error < 4.0, error  # measured 2.05: the search renders diffuse only, the photo is shaded
    assert not system.recover_instance(1, 5)  # already right: kept


def test_the_recovery_is_built_when_enabled_and_removal_is_on(tiny_die_scene_dir: Path) -> None:
    base = ["data=bop", f"data.scene_dir={tiny_die_scene_dir}", "rasterizer=torch", "model.surfels.count=200",
            "trainer.max_steps=10"]
    for extra, built in ((["callbacks.pose_recovery.enabled=true"], True), ([], False),
                         (["callbacks.pose_recovery.enabled=true", "callbacks.instance_removal.enabled=false"], False)):
        cfg = compose_config(base + extra)
        scene = load_scene(cfg.data)
        system = build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
        assert isinstance(system.recovery, PoseRecovery) == built, extra
