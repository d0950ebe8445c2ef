"""Diagnostic images: shapes, ranges, and the per-instance error map."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from moomins.callbacks.image_logging import diagnostic_images, heatmap
from moomins.masking import masked_targets
from moomins.strategy.removal import CheckRender


def test_diagnostic_images_are_rgb_in_range_and_show_each_instance_error() -> None:
    H, W = 6, 8
    visible = torch.zeros(2, H, W, dtype=torch.bool)
    visible[0, :, :4] = True
    visible[1, :, 4:] = True
    reference = torch.zeros(H, W, 1)
    estimate = torch.zeros(H, W, 1)
    estimate[:, 4:] = 0.5  # instance 1 is wrong everywhere
    normal = torch.zeros(H, W, 3)
    normal[..., 2] = -1.0
    raster = SimpleNamespace(alpha=torch.ones(H, W, 1), normal=normal)
    # the photo (and background) black: the reference I_mask^ref is black too
    targets = masked_targets(torch.zeros(H, W, 1), visible, visible, torch.tensor([True, True]), torch.zeros(1))
    assert torch.equal(targets.target, reference) and targets.kept_index.tolist() == [0, 1]
    images = diagnostic_images(CheckRender(targets, estimate, raster), visible)
    assert set(images) == {"target", "render", "error", "instance_error", "alpha", "normals"}
    for name, image in images.items():
        assert image.shape == (H, W, 3) and float(image.min()) >= 0 and float(image.max()) <= 1, name
    # the worst instance is white in the per-instance map, the perfect one black
    assert torch.allclose(images["instance_error"][:, 4:], torch.ones(H, 4, 3))
    assert float(images["instance_error"][:, :4].abs().sum()) == 0
    # camera-facing normal (0, 0, -1) maps to (0.5, 0.5, 0)
    assert torch.allclose(images["normals"][0, 0], torch.tensor([0.5, 0.5, 0.0]))


def test_heatmap_is_black_outside_and_zero_safe() -> None:
    assert float(heatmap(torch.zeros(3, 3)).sum()) == 0
    valid = torch.tensor([[True, False]])
    out = heatmap(torch.tensor([[1.0, 5.0]]), valid)
    assert torch.allclose(out[0, 0], torch.ones(3)) and float(out[0, 1].sum()) == 0
