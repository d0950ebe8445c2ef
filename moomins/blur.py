"""The Gaussian blur of the coarse-to-fine phase (not in the paper; :mod:`moomins.schedule` says how much).

The training step blurs the masked render, the masked target, the rendered alpha and the kept
amodal masks by the same sigma while the phase lasts (``model.coarse_to_fine``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def gaussian_blur(image: Tensor, sigma_px: float) -> Tensor:
    """(H, W, C) image blurred by a separable Gaussian of ``sigma_px`` (zero padding, renormalised
    at the border so that a constant image stays constant)."""
    if sigma_px <= 0:
        return image
    radius = max(1, int(round(3.0 * sigma_px)))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype, device=image.device)
    kernel = torch.exp(-0.5 * (x / sigma_px) ** 2)
    kernel = kernel / kernel.sum()
    channels = image.shape[-1]
    planes = image.permute(2, 0, 1)[None]  # (1, C, H, W)
    ones = torch.ones_like(planes[:, :1])

    def separable(t: Tensor) -> Tensor:
        c = t.shape[1]
        t = F.conv2d(t, kernel.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, radius), groups=c)
        return F.conv2d(t, kernel.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(radius, 0), groups=c)

    blurred = separable(planes) / separable(ones)
    return blurred[0].permute(1, 2, 0).reshape(image.shape[:-1] + (channels,))
