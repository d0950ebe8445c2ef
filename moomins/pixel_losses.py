"""The loss terms of :mod:`moomins.losses` computed on a :class:`~moomins.pixel_domain.PixelDomain`.

Each function returns the same scalar as its full-image counterpart (the mean over every pixel of
the image), from per-pixel arrays (n, D) on the domain plus the known value of the pixels outside
it (:mod:`moomins.pixel_domain` says why that is exact): only the order of the sums differs. The
training step uses these; tests hold them against the full-image functions, values and gradients.
"""

from __future__ import annotations

from typing import Optional

import kornia
import torch
from torch import Tensor

from moomins.losses import BCE_EPS, SSIM_C1, SSIM_C2, SSIM_SIGMA, SSIM_WINDOW, facing_unit_normals
from moomins.pixel_domain import PixelDomain, TilePatches, pixel_rays

SSIM_TILE = 16  # tile side of the windowed SSIM; (16 + 10)^2 patch pixels per 16^2 outputs


def ssim_from_moments(mu_x: Tensor, mu_y: Tensor, xx: Tensor, yy: Tensor, xy: Tensor) -> Tensor:
    """SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x^2 + s_y^2 + C2)) from the
    windowed means of x, y, x^2, y^2, x y (3DGS's SSIM, in kornia's order of operations)."""
    mu_x_sq, mu_y_sq, mu_xy = mu_x**2, mu_y**2, mu_x * mu_y
    num = (2.0 * mu_xy + SSIM_C1) * (2.0 * (xy - mu_xy) + SSIM_C2)
    den = (mu_x_sq + mu_y_sq + SSIM_C1) * ((xx - mu_x_sq) + (yy - mu_y_sq) + SSIM_C2)
    return num / den


def window_matrix(window: Tensor, tile: int) -> Tensor:
    """(tile + len(window) - 1, tile): column j holds the window at rows j..j+len(window)-1, so that
    ``patch_rows @ matrix`` filters every row of a patch ("valid", as a convolution without padding)."""
    taps = window.numel()
    matrix = window.new_zeros(tile + taps - 1, tile)
    for j in range(tile):
        matrix[j:j + taps, j] = window
    return matrix


def ssim_sum_on_tiles(est: Tensor, ref: Tensor, patches: TilePatches) -> Tensor:
    """The sum of the SSIM map over the tiles' pixels inside the image and over channels.

    The separable 11-tap window is applied as two matrix products per patch (one GEMM over all
    patches for each direction): measured 10x faster, forward and backward, than the grouped
    convolutions of the same filter on these many small planes.

    Args:
        est, ref: (n + 1, C) the domain's values, then the constant slot's (the background).
        patches: ``PixelDomain.tiles(tile, 5)`` (the halo of the 11x11 window).
    """
    t, size, _ = patches.slots.shape
    tile, channels = patches.tile, est.shape[1]
    index = patches.slots.reshape(-1)
    x = est.index_select(0, index).view(t, size, size, channels)
    y = ref.index_select(0, index).view(t, size, size, channels)
    maps = torch.stack([x, y, x * x, y * y, x * y], dim=0)  # (5, t, rows, columns, C)
    window = kornia.filters.get_gaussian_kernel1d(SSIM_WINDOW, SSIM_SIGMA, device=est.device, dtype=est.dtype)
    matrix = window_matrix(window.reshape(-1), tile)  # (size, tile)
    # Filter along the rows: (5, t, rows, C, columns) @ (columns, tile) as one GEMM ...
    maps = (maps.permute(0, 1, 2, 4, 3).reshape(-1, size) @ matrix).view(5, t, size, channels, tile)
    # ... then along the columns: (5, t, C, tile, rows) @ (rows, tile) -> (5, t, C, tile x, tile y).
    maps = (maps.permute(0, 1, 3, 4, 2).reshape(-1, size) @ matrix).view(5, t, channels, tile, tile)
    ssim = ssim_from_moments(*maps.unbind(0))
    if bool(patches.inside.all()):
        return ssim.sum()
    inside = patches.inside.transpose(1, 2)[:, None]  # (t, 1, tile x, tile y)
    return torch.where(inside, ssim, torch.zeros_like(ssim)).sum()


def photometric_loss_on(domain: PixelDomain, est: Tensor, ref: Tensor, background: Tensor, lam: float,
                        patches: Optional[TilePatches] = None) -> Tensor:
    """L_p = (1 − λ) L1 + λ (1 − SSIM), Eq. (photometric loss), MooMIns Sec. 4.4, on the domain.

    est, ref: (n, C) masked render and masked reference on the domain; background (C,): their
    value everywhere else (L1 0 there; SSIM 1 on the pixels that ``patches``, the tiles within
    5 px of the domain, leave out). ``patches`` default: ``domain.tiles(SSIM_TILE, 5)``.
    """
    channels = est.shape[1]
    total = domain.size * channels
    l1 = (est - ref).abs().sum() / total
    patches = patches if patches is not None else domain.tiles(SSIM_TILE, SSIM_WINDOW // 2)
    bg = background.to(est.dtype).reshape(1, channels)
    ssim_sum = ssim_sum_on_tiles(torch.cat([est, bg]), torch.cat([ref, bg]), patches)
    ssim_mean = (ssim_sum + channels * (domain.size - patches.count)) / total
    return (1.0 - lam) * l1 + lam * (1.0 - ssim_mean)


def mask_bce_loss_on(domain: PixelDomain, alpha: Tensor, m_a_kept: Tensor, ignore: Optional[Tensor] = None,
                     eps: float = BCE_EPS) -> Tensor:
    """L_m of :func:`moomins.losses.mask_bce_loss`, Eq. (background loss), MooMIns Sec. 4.4, on the domain.

    alpha, m_a_kept, ignore: (n, 1) or (n,) on the domain; outside it alpha = 0 (clamped to eps)
    and the mask 0, so each pixel there adds -log(1 - eps).
    """
    a = alpha.reshape(-1).clamp(eps, 1.0 - eps)
    m = m_a_kept.reshape(-1).to(a.dtype)
    bce = -(m * torch.log(a) + (1.0 - m) * torch.log1p(-a))
    if ignore is not None:
        bce = bce * (1.0 - ignore.reshape(-1).to(a.dtype))
    outside = -torch.log1p(-a.new_zeros(()).clamp(eps, 1.0 - eps))
    return (bce.sum() + outside * (domain.size - domain.n)) / domain.size


def normals_from_depth_on(domain: PixelDomain, depth: Tensor, K: Tensor) -> Tensor:
    """:func:`moomins.losses.normals_from_depth` (n, 3) at the domain's pixels from its depth (n, 1).

    A neighbour outside the domain has depth 0 (nothing is rendered there), which makes the normal
    zero, as in the full image; so do the image border pixels.
    """
    neighbours, interior = domain.neighbour_slots()
    z = depth.reshape(-1)
    z_near = torch.cat([z, z.new_zeros(1)]).index_select(0, neighbours.reshape(-1)).view(4, -1)
    # The rays of the pixel and of its neighbours x - 1, x + 1, y - 1, y + 1 in one gather; a
    # border pixel's neighbours are clamped into the image (its normal is zero: not ``valid``).
    offsets = torch.tensor([0, -1, 1, -domain.width, domain.width], device=domain.index.device)
    around = (domain.index[None, :] + offsets[:, None]).clamp(0, domain.size - 1)
    rays = pixel_rays(K.to(depth.dtype), around.reshape(-1), domain.height, domain.width).view(5, -1, 3)
    points = z_near[:, :, None] * rays[1:]
    valid = interior & (z > 0) & (z_near > 0).all(dim=0)
    return facing_unit_normals(points[1] - points[0], points[3] - points[2], rays[0], valid)


def normal_consistency_loss_on(domain: PixelDomain, normal: Tensor, depth: Tensor, alpha: Tensor,
                               K: Tensor) -> Tensor:
    """L_n of :func:`moomins.losses.normal_consistency_loss` (2DGS) on the domain: normal (n, 3), depth
    and alpha (n, 1); every pixel outside it renders a zero normal and adds 1."""
    n_surf = normals_from_depth_on(domain, depth, K) * alpha.detach()
    return ((1.0 - (normal * n_surf).sum(-1)).sum() + (domain.size - domain.n)) / domain.size


def distortion_loss_on(domain: PixelDomain, distortion: Tensor) -> Tensor:
    """L_d of :func:`moomins.losses.distortion_loss` on the domain (distortion (n, 1); 0 outside it)."""
    return distortion.sum() / domain.size


__all__ = ["photometric_loss_on", "mask_bce_loss_on", "normal_consistency_loss_on", "distortion_loss_on",
           "normals_from_depth_on", "ssim_sum_on_tiles", "ssim_from_moments", "SSIM_TILE"]
