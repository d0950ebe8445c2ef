"""Coarse-to-fine blur and the mask-boundary band (moomins additions, not in the paper)."""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage

from moomins.blur import gaussian_blur
from moomins.losses import mask_bce_loss
from moomins.schedule import coarse_to_fine_sigma
from moomins.masking import boundary_band


def test_gaussian_blur_matches_scipy_away_from_the_border() -> None:
    image = torch.rand(40, 50, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    sigma = 1.7
    ours = gaussian_blur(image, sigma).numpy()
    radius = int(round(3 * sigma))
    for c in range(2):
        ref = ndimage.gaussian_filter(image[..., c].numpy(), sigma, truncate=radius / sigma, mode="constant")
        inner = (slice(radius, -radius), slice(radius, -radius))
        assert np.allclose(ours[..., c][inner], ref[inner], atol=1e-12)


def test_gaussian_blur_keeps_constants_at_the_border_and_zero_sigma_is_identity() -> None:
    image = torch.full((9, 7, 3), 0.4)
    assert torch.allclose(gaussian_blur(image, 2.5), image, atol=1e-6)
    assert gaussian_blur(image, 0.0) is image


def test_blur_schedule_is_linear_and_ends_at_zero() -> None:
    assert coarse_to_fine_sigma(0, 6.0, 100) == 6.0
    assert abs(coarse_to_fine_sigma(25, 6.0, 100) - 4.5) < 1e-12
    assert coarse_to_fine_sigma(100, 6.0, 100) == 0.0 and coarse_to_fine_sigma(500, 6.0, 100) == 0.0
    assert coarse_to_fine_sigma(0, 6.0, 0) == 0.0  # disabled


def test_boundary_band_brute_force() -> None:
    rng = np.random.default_rng(1)
    mask = ndimage.binary_opening(rng.random((30, 30)) > 0.4, iterations=2)
    for width in (1, 2):
        band = boundary_band(torch.from_numpy(mask), width).numpy()
        ref = np.zeros_like(mask, dtype=bool)
        for y in range(30):
            for x in range(30):
                window = mask[max(0, y - width):y + width + 1, max(0, x - width):x + width + 1]
                ref[y, x] = window.any() and not window.all()
        # a pixel is in the band when its (2w+1)^2 window holds both mask and background,
        # the image outside counting as neither (max/min pooling ignore the padding)
        assert np.array_equal(band.astype(bool), ref)
    assert boundary_band(torch.from_numpy(mask), 0).sum() == 0


def test_mask_loss_ignores_the_band_but_keeps_the_mean_over_all_pixels() -> None:
    alpha = torch.rand(6, 5, generator=torch.Generator().manual_seed(2)).clamp(0.05, 0.95)
    mask = (torch.arange(30).reshape(6, 5) % 3 == 0).float()
    ignore = torch.zeros(6, 5)
    ignore[2:4] = 1.0
    full = -(mask * alpha.log() + (1 - mask) * (1 - alpha).log())
    expected = (full * (1 - ignore)).sum() / 30
    assert torch.allclose(mask_bce_loss(alpha, mask, ignore=ignore), expected)
    assert torch.allclose(mask_bce_loss(alpha, mask), full.mean())
