"""The dense-in-chunks baseline: every pixel against every surfel, vectorised, plain autograd.

What a straightforward torch rasterizer does without binning: for a chunk of pixels, evaluate the
2DGS pair math (``moomins/rasterizers/base.py``) against all M surfels in compositing order as
(P, M) tensors, composite with a cumulative product (the stop as T_incl >= 1e-4), reduce to the
outputs, and backpropagate the chunk's share of the loss before the next chunk (the loss is a sum
over pixels, so the gradient is the sum of the chunks'). Its cost is the same for every pixel, so
timing a slice of the image and scaling by (H W / slice) is exact up to noise.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch
from torch import Tensor

from moomins.rasterizers.base import ALPHA_MAX, ALPHA_MIN, PARALLEL_RATIO, T_STOP
from moomins.rasterizers.projection import ndc_depth, project_surfels


def dense_slice(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, features: Tensor, K: Tensor,
    width: int, height: int, background: Optional[Tensor], near: float, far: float,
    pixels: Tensor, loss_of: Callable[[dict[str, Tensor], Tensor], tuple[list, list]],
    pairs_per_chunk: int = 1 << 20,
) -> dict[str, float]:
    """Forward and backward over the pixel indices ``pixels`` (flat, y * W + x).

    ``loss_of(outputs, pixel_ids)`` gives the chunk's (outputs, their gradients) for backward.
    Returns {"forward_s", "backward_s", "pairs"}; gradients accumulate in the leaves' ``.grad``.
    """
    import time

    sync = torch.cuda.synchronize if means.is_cuda else (lambda: None)
    sync()
    t0 = time.perf_counter()
    proj = project_surfels(means, quats, scales, opacities, K, width, height, near, far)
    live = proj.order[proj.visible[proj.order]]  # compositing order, visible only
    ray = proj.ray_transforms[live]
    centre = proj.centers[live]
    opac = proj.opacities[live]
    vals = torch.cat([features, proj.normals], 1)[live]
    n_feat = features.shape[1]
    m = live.shape[0]
    chunk = max(1, pairs_per_chunk // max(m, 1))
    forward = backward = 0.0
    sync()
    forward += time.perf_counter() - t0
    for start in range(0, pixels.shape[0], chunk):
        ids = pixels[start:start + chunk]
        t0 = time.perf_counter()
        out = _composite(ids, width, ray, centre, opac, vals, n_feat, background, near, far)
        tensors, grads = loss_of(out, ids)
        sync()
        t1 = time.perf_counter()
        torch.autograd.backward(tensors, grads, retain_graph=True)
        sync()
        forward += t1 - t0
        backward += time.perf_counter() - t1
    # The projection's share of the backward is inside the first chunk's backward (retained graph).
    return {"forward_s": forward, "backward_s": backward, "pairs": float(pixels.shape[0] * m)}


def _composite(ids: Tensor, width: int, ray: Tensor, centre: Tensor, opac: Tensor, vals: Tensor,
               n_feat: int, background: Optional[Tensor], near: float, far: float) -> dict[str, Tensor]:
    dtype = ray.dtype
    x = (ids % width).to(dtype)[:, None, None]
    y = torch.div(ids, width, rounding_mode="floor").to(dtype)[:, None, None]
    tu, tv, tw = ray[None, :, 0], ray[None, :, 1], ray[None, :, 2]
    q = torch.linalg.cross(x * tw - tu, y * tw - tv, dim=-1)  # (P, M, 3)
    qx, qy, qz = q.unbind(-1)
    grazing = qx * qx + qy * qy >= PARALLEL_RATIO * qz * qz
    qz = torch.where(grazing, torch.ones_like(qz), qz)
    u, v = qx / qz, qy / qz
    rho3 = torch.where(grazing, torch.full_like(u, float("inf")), u * u + v * v)
    rho2 = 2.0 * ((x[..., 0] - centre[None, :, 0]) ** 2 + (y[..., 0] - centre[None, :, 1]) ** 2)
    use3 = rho3 <= rho2
    z = torch.where(use3 & ~grazing, u * tw[..., 0] + v * tw[..., 1] + tw[..., 2], tw[..., 2].expand_as(u))
    alpha = (opac[None] * torch.exp(-0.5 * torch.minimum(rho3, rho2))).clamp_max(ALPHA_MAX)
    alpha = torch.where((alpha >= ALPHA_MIN) & (z >= near), alpha, torch.zeros_like(alpha))
    f = 1.0 - alpha
    t_incl = torch.cumprod(f, 1)
    keep = t_incl >= T_STOP
    w = torch.where(keep, alpha * t_incl / f, torch.zeros_like(alpha))
    acc = w @ vals  # (P, C)
    a = w.sum(1, keepdim=True)
    t_final = 1.0 - a
    zk = z.clamp_min(near)
    depth = (w * zk).sum(1, keepdim=True) / a.clamp_min(1e-12)
    md = ndc_depth(zk, near, far)
    mean = (w * md).sum(1, keepdim=True) / a.clamp_min(1e-12)
    distortion = a * (w * (md - mean) ** 2).sum(1, keepdim=True)
    feats = acc[:, :n_feat] + (t_final * background if background is not None else 0.0)
    # Median: the last contributing pair with incoming T > 0.5.
    t_excl = t_incl / f
    marks = (t_excl > 0.5) & (alpha > 0)
    last = (marks * torch.arange(1, marks.shape[1] + 1, device=marks.device)).amax(1)
    median = torch.where(last > 0, zk.gather(1, (last - 1).clamp_min(0)[:, None])[:, 0], torch.zeros_like(last, dtype=dtype))
    return {"features": feats, "alpha": a, "normal": acc[:, n_feat:n_feat + 3], "depth": depth,
            "median_depth": median[:, None], "distortion": distortion}


__all__ = ["dense_slice"]
