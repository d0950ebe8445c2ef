"""The loss terms of MooMIns (Sec. 4.4), each a pure function of tensors.

    L = L_p + β L_m + γ L_n + δ L_d        (Eq. "Final Loss"; β = 1, γ = 0.05, δ = 1000)

L_p is the photometric loss on the masked images (:mod:`moomins.masking`), L_m the background
(alpha BCE) loss, L_n and L_d the 2DGS normal-consistency and depth-distortion regularisers
(Huang et al. 2024, ``REFERENCES.md``). Images are (H, W, C), per-pixel maps (H, W, 1).
"""

from __future__ import annotations

from typing import Mapping, Optional

import kornia
import torch
import torch.nn.functional as F
from torch import Tensor

from moomins.errors import ConfigError
from moomins.geometry import pixel_rays

SSIM_WINDOW = 11  # 3DGS: an 11×11 Gaussian window, sigma 1.5 (kornia's fixed sigma)
SSIM_SIGMA = 1.5
SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2  # (0.01 L)^2, (0.03 L)^2 for images in [0, 1] (L = 1)
BCE_EPS = 1e-6


def _to_nchw(image: Tensor) -> Tensor:
    if image.dim() != 3:
        raise ConfigError(f"losses: images must be (H, W, C), got shape {tuple(image.shape)}")
    return image.permute(2, 0, 1)[None]


def ssim_map(est: Tensor, ref: Tensor) -> Tensor:
    """Per-pixel SSIM (H, W, C) of two (H, W, C) images in [0, 1], any C (C = 1 for grey).

    3DGS's SSIM: 11×11 Gaussian window with sigma 1.5, C1 = 0.01², C2 = 0.03², computed by kornia.
    Deviation: kornia pads the image borders by reflection where 3DGS zero-pads; the maps differ
    only within 5 pixels of the image border (in MooMIns mostly background).
    """
    out = kornia.metrics.ssim(_to_nchw(est), _to_nchw(ref), SSIM_WINDOW, max_val=1.0, eps=0.0, padding="same")
    return out[0].permute(1, 2, 0)


def l1_loss(est: Tensor, ref: Tensor) -> Tensor:
    """Mean absolute difference of two images (a scalar)."""
    return (est - ref).abs().mean()


def photometric_loss(est: Tensor, ref: Tensor, lam: float) -> Tensor:
    """L_p = (1 − λ) L1(I_ref,mask, I_est,mask) + λ (1 − SSIM), Eq. (photometric loss), MooMIns Sec. 4.4.

    Args:
        est: (H, W, C) masked render I_est,mask.
        ref: (H, W, C) masked reference I_ref,mask.
        lam: λ, the D-SSIM weight (``model.loss.lambda_ssim``; 3DGS's is 0.2).

    Returns:
        a scalar.
    """
    return (1.0 - lam) * l1_loss(est, ref) + lam * (1.0 - ssim_map(est, ref).mean())


def mask_bce_loss(alpha: Tensor, m_a_kept: Tensor, eps: float = BCE_EPS,
                  ignore: Optional[Tensor] = None) -> Tensor:
    """L_m = −mean(M_a,kept log α + (1 − M_a,kept) log(1 − α)), Eq. (background loss), MooMIns Sec. 4.4.

    The rendered opacity α is M_a,kept^est of the paper. α is clamped to [eps, 1 − eps] so that a
    fully transparent or saturated pixel gives a finite loss (and no gradient past the clamp).

    Args:
        alpha: (H, W, 1) or (H, W) rendered opacity.
        m_a_kept: (H, W) (or (H, W, 1)) amodal masks of the kept instances, in {0, 1}.
        ignore: optional (H, W) {0, 1}: pixels left out (the mask-boundary band of
            ``masking.boundary_band``); the mean still runs over all pixels so that β keeps
            its meaning.

    Returns:
        a scalar.
    """
    a = alpha.reshape(m_a_kept.shape[:2]).clamp(eps, 1.0 - eps)
    m = m_a_kept.reshape(a.shape).to(a.dtype)
    bce = -(m * torch.log(a) + (1.0 - m) * torch.log1p(-a))
    if ignore is not None:
        bce = bce * (1.0 - ignore.reshape(a.shape).to(a.dtype))
    return bce.mean()


def normals_from_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Unit surface normals (H, W, 3) from a depth map (H, W, 1), facing the camera (2DGS's n_surf).

    Points P = depth · K^-1 (x, y, 1); the normal is the normalised cross product of the central
    differences P(x+1) − P(x−1) and P(y+1) − P(y−1), flipped so that n · P <= 0. Pixels on the
    image border, and pixels whose own or any neighbour's depth is <= 0 (nothing rendered there),
    get a zero normal. The second rule is a deviation from 2DGS, whose scenes are covered
    everywhere: here the background is empty and a difference reaching into it would point to
    the camera centre and produce a meaningless normal along every silhouette.
    """
    height, width = depth.shape[:2]
    z = depth[..., 0]
    rays = pixel_rays(K.to(depth.dtype), height, width)
    points = z[..., None] * rays
    dx = points[1:-1, 2:] - points[1:-1, :-2]
    dy = points[2:, 1:-1] - points[:-2, 1:-1]
    valid = (z[1:-1, 1:-1] > 0) & (z[1:-1, 2:] > 0) & (z[1:-1, :-2] > 0) & (z[2:, 1:-1] > 0) & (z[:-2, 1:-1] > 0)
    inner = facing_unit_normals(dx, dy, rays[1:-1, 1:-1], valid)
    return F.pad(inner.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def facing_unit_normals(dx: Tensor, dy: Tensor, rays: Tensor, valid: Tensor) -> Tensor:
    """normalise(dx x dy) (..., 3) flipped to face the camera (n . ray <= 0), zero where not ``valid`` (...)."""
    n = F.normalize(torch.cross(dx, dy, dim=-1), dim=-1)
    facing = torch.where((n * rays).sum(-1, keepdim=True) > 0, -n, n)
    return torch.where(valid[..., None], facing, torch.zeros_like(facing))


def normal_consistency_loss(normal: Tensor, depth: Tensor, alpha: Tensor, K: Tensor) -> Tensor:
    """L_n = mean(1 − ⟨N_rendered, n_surf · α_detached⟩), the 2DGS normal consistency (Huang et al. 2024).

    As 2DGS: N_rendered is the rasterizer's un-normalised alpha-weighted normal sum, n_surf the
    unit normal of the rendered depth (:func:`normals_from_depth`), weighted by the detached
    alpha, averaged over all pixels. Gradients reach the surfel normals and, through n_surf, the
    depth.

    Which depth: pass the MEDIAN depth. 2DGS uses the median for bounded scenes (its depth_ratio =
    1 on DTU) and the expected depth for unbounded ones; MooMIns' objects in a bin are bounded,
    and at silhouettes and between layered surfels the alpha-normalised expected depth is an
    average of several surfaces, whose differences are not a surface normal.

    Args:
        normal: (H, W, 3) rendered normal (un-normalised).
        depth: (H, W, 1) median (or expected) depth.
        alpha: (H, W, 1) rendered opacity.
        K: (3, 3) intrinsics.

    Returns:
        a scalar.
    """
    n_surf = normals_from_depth(depth, K) * alpha.detach()
    return (1.0 - (normal * n_surf).sum(-1)).mean()


def distortion_loss(distortion: Tensor) -> Tensor:
    """L_d = mean over pixels of the rendered 2DGS depth distortion sum_ij w_i w_j (m_i − m_j)² (H, W, 1)."""
    return distortion.mean()


def total_loss(terms: Mapping[str, Optional[Tensor]], weights: Mapping[str, float]) -> tuple[Tensor, dict[str, Tensor]]:
    """L = L_p + β L_m + γ L_n + δ L_d, Eq. (final loss), MooMIns Sec. 4.4.

    Args:
        terms: unweighted scalar terms by name ("photometric", "mask", "normal", "distortion");
            None for a term that is off at this step (not computed; it counts 0).
        weights: the weight of every term by name (``model.loss.weights``: 1, β, γ, δ).

    Returns:
        (loss, weighted): the scalar sum and every term weighted (0 while off), for logging.
    """
    like = next((t for t in terms.values() if t is not None), None)
    zero = like.new_zeros(()) if like is not None else torch.zeros(())
    weighted = {name: zero if value is None else float(weights[name]) * value for name, value in terms.items()}
    return sum(weighted.values(), zero), weighted
