"""A brute-force 2DGS rasterizer: every pixel against every surfel, float64, plain autograd.

Written from the definitions in ``moomins/rasterizers/base.py`` and independently of the backends
(its own quaternion conversion, its own ray transforms, no footprint boxes, no binning): it is the
ground truth the backends are tested against. Only for tiny scenes (it loops over surfels).

``means2d_shift`` (M,2), when given, shifts each projected centre by that many NDC units by moving
the surfel parallel to the image plane; d(loss)/d(shift) at zero is what ``means2d.grad`` must be.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def _rotation(quats: Tensor) -> Tensor:
    # Rodrigues-free: R = (w^2 - v.v) I + 2 v v^T + 2 w [v]_x for a unit quaternion (w, v).
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, v = q[:, :1], q[:, 1:]
    eye = torch.eye(3, dtype=q.dtype).expand(q.shape[0], 3, 3)
    cross = torch.zeros(q.shape[0], 3, 3, dtype=q.dtype)
    cross[:, 0, 1], cross[:, 0, 2] = -v[:, 2], v[:, 1]
    cross[:, 1, 0], cross[:, 1, 2] = v[:, 2], -v[:, 0]
    cross[:, 2, 0], cross[:, 2, 1] = -v[:, 1], v[:, 0]
    vv = (v * v).sum(-1)[:, None, None]
    return (w[:, :, None] ** 2 - vv) * eye + 2 * v[:, :, None] * v[:, None, :] + 2 * w[:, :, None] * cross


def dense_rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    K: Tensor,
    width: int,
    height: int,
    background: Optional[Tensor] = None,
    near: float = 0.01,
    far: float = 1e10,
    means2d_shift: Optional[Tensor] = None,
) -> dict[str, Tensor]:
    """All outputs of the contract as (H,W,·) tensors, plus ``hit`` (M,): the surfel contributed
    to at least one pixel (a backend's ``visible`` must be True for each of these)."""
    f64 = torch.float64
    means, quats, scales = means.to(f64), quats.to(f64), scales.to(f64)
    opacities, features, K = opacities.to(f64), features.to(f64), K.to(f64)
    n_surfels, n_channels = features.shape
    rot = _rotation(quats)
    if means2d_shift is not None:
        shift_px = means2d_shift.to(f64) * torch.tensor([width / 2.0, height / 2.0], dtype=f64)
        # Moving p by z K^-1 (dx, dy, 0) moves its projection by exactly (dx, dy) pixels.
        lateral = torch.cat([shift_px, torch.zeros(n_surfels, 1, dtype=f64)], 1) @ torch.linalg.inv(K).T
        means = means + lateral * means[:, 2:3]

    ys, xs = torch.meshgrid(torch.arange(height, dtype=f64), torch.arange(width, dtype=f64), indexing="ij")
    x, y = xs.reshape(-1), ys.reshape(-1)
    n_pix = x.shape[0]

    transmittance = torch.ones(n_pix, dtype=f64)
    done = torch.zeros(n_pix, dtype=torch.bool)
    out_feat = torch.zeros(n_pix, n_channels, dtype=f64)
    out_alpha = torch.zeros(n_pix, dtype=f64)
    out_normal = torch.zeros(n_pix, 3, dtype=f64)
    out_depth_sum = torch.zeros(n_pix, dtype=f64)
    out_median = torch.zeros(n_pix, dtype=f64)
    out_dist = torch.zeros(n_pix, dtype=f64)
    acc_w = torch.zeros(n_pix, dtype=f64)
    acc_wm = torch.zeros(n_pix, dtype=f64)
    acc_wm2 = torch.zeros(n_pix, dtype=f64)
    hit = torch.zeros(n_surfels, dtype=torch.bool)

    order = sorted(range(n_surfels), key=lambda i: (float(means[i, 2].detach()), i))
    for i in order:
        p = means[i]
        if not (near < float(p[2]) < far) or float(opacities[i]) <= 1.0 / 255.0:
            continue
        tu, tv, n = rot[i, :, 0], rot[i, :, 1], rot[i, :, 2]
        # M = K [s_u t_u, s_v t_v, p]; rows are T_u, T_v, T_w.
        M = K @ torch.stack([scales[i, 0] * tu, scales[i, 1] * tv, p], dim=1)
        Tu, Tv, Tw = M[0], M[1], M[2]
        hu = x[:, None] * Tw[None] - Tu[None]
        hv = y[:, None] * Tw[None] - Tv[None]
        q = torch.linalg.cross(hu, hv, dim=-1)
        qxy2 = q[:, 0] ** 2 + q[:, 1] ** 2
        grazing = qxy2 >= 1e4 * q[:, 2] ** 2
        qz = torch.where(grazing, torch.ones_like(q[:, 2]), q[:, 2])
        u, v = q[:, 0] / qz, q[:, 1] / qz
        rho3 = torch.where(grazing, torch.full_like(u, float("inf")), u * u + v * v)
        center = M[:2, 2] / M[2, 2]
        rho2 = 2.0 * ((x - center[0]) ** 2 + (y - center[1]) ** 2)
        use3 = rho3 <= rho2
        rho = torch.where(use3, rho3, rho2)
        depth = torch.where(use3, torch.where(grazing, Tw[2], u * Tw[0] + v * Tw[1] + Tw[2]), Tw[2])
        alpha = torch.clamp(opacities[i] * torch.exp(-0.5 * rho), max=0.99)
        hits = (alpha >= 1.0 / 255.0) & (depth >= near)
        if bool(hits.any()):
            hit[i] = True
        test_t = transmittance * (1 - alpha)
        stop = hits & ~done & (test_t < 1e-4)
        done = done | stop
        take = hits & ~done
        w = torch.where(take, alpha * transmittance, torch.zeros_like(alpha))
        normal = n * (-1.0 if float(n @ p) > 0 else 1.0)
        m = (far / (far - near)) * (1 - near / torch.where(take, depth, torch.ones_like(depth)))
        out_dist = out_dist + w * (m * m * acc_w + acc_wm2 - 2 * m * acc_wm)
        acc_w, acc_wm, acc_wm2 = acc_w + w, acc_wm + w * m, acc_wm2 + w * m * m
        out_median = torch.where(take & (transmittance > 0.5), depth, out_median)
        out_feat = out_feat + w[:, None] * features[i][None]
        out_alpha = out_alpha + w
        out_normal = out_normal + w[:, None] * normal[None]
        out_depth_sum = out_depth_sum + w * depth
        transmittance = torch.where(take, transmittance * (1 - alpha), transmittance)

    if background is not None:
        out_feat = out_feat + transmittance[:, None] * background.to(f64)[None]
    safe_alpha = torch.where(out_alpha > 0, out_alpha, torch.ones_like(out_alpha))
    depth = torch.where(out_alpha > 0, out_depth_sum / safe_alpha, torch.zeros_like(out_alpha))

    def image(t: Tensor) -> Tensor:
        return t.reshape(height, width, -1)

    return {
        "features": image(out_feat),
        "alpha": image(out_alpha),
        "normal": image(out_normal),
        "depth": image(depth),
        "median_depth": image(out_median),
        "distortion": image(out_dist),
        "transmittance": image(transmittance),
        "hit": hit,
    }
