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
    pixels = _Pixels(x.shape[0], n_channels)
    hit = torch.zeros(n_surfels, dtype=torch.bool)
    order = sorted(range(n_surfels), key=lambda i: (float(means[i, 2].detach()), i))
    for i in order:
        p = means[i]
        if not (near < float(p[2]) < far) or float(opacities[i]) <= 1.0 / 255.0:
            continue
        alpha, depth = _alpha_and_depth(K, rot[i], scales[i], p, opacities[i], x, y)
        hits = (alpha >= 1.0 / 255.0) & (depth >= near)
        if bool(hits.any()):
            hit[i] = True
        n = rot[i, :, 2]
        normal = n * (-1.0 if float(n @ p) > 0 else 1.0)
        pixels.composite(alpha, depth, hits, normal, features[i], near, far)
    return {**pixels.images(background, height, width), "hit": hit}


def _alpha_and_depth(K: Tensor, rot: Tensor, scale: Tensor, p: Tensor, opacity: Tensor, x: Tensor,
                     y: Tensor) -> tuple[Tensor, Tensor]:
    """One surfel's alpha and ray-splat intersection depth at every pixel (x, y), per base.py."""
    tu, tv = rot[:, 0], rot[:, 1]
    # M = K [s_u t_u, s_v t_v, p]; rows are T_u, T_v, T_w.
    M = K @ torch.stack([scale[0] * tu, scale[1] * tv, p], dim=1)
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
    alpha = torch.clamp(opacity * torch.exp(-0.5 * rho), max=0.99)
    return alpha, depth


class _Pixels:
    """The running per-pixel state of front-to-back compositing, flat over the image's pixels."""

    def __init__(self, n_pix: int, n_channels: int) -> None:
        f64 = torch.float64
        self.transmittance = torch.ones(n_pix, dtype=f64)
        self.done = torch.zeros(n_pix, dtype=torch.bool)
        self.feat = torch.zeros(n_pix, n_channels, dtype=f64)
        self.alpha = torch.zeros(n_pix, dtype=f64)
        self.normal = torch.zeros(n_pix, 3, dtype=f64)
        self.depth_sum = torch.zeros(n_pix, dtype=f64)
        self.median = torch.zeros(n_pix, dtype=f64)
        self.dist = torch.zeros(n_pix, dtype=f64)
        self.acc_w = torch.zeros(n_pix, dtype=f64)
        self.acc_wm = torch.zeros(n_pix, dtype=f64)
        self.acc_wm2 = torch.zeros(n_pix, dtype=f64)

    def composite(self, alpha: Tensor, depth: Tensor, hits: Tensor, normal: Tensor, feature: Tensor,
                  near: float, far: float) -> None:
        """Add one surfel behind everything added so far (the stop rule and the sums of base.py)."""
        transmittance = self.transmittance
        test_t = transmittance * (1 - alpha)
        stop = hits & ~self.done & (test_t < 1e-4)
        self.done = self.done | stop
        take = hits & ~self.done
        w = torch.where(take, alpha * transmittance, torch.zeros_like(alpha))
        m = (far / (far - near)) * (1 - near / torch.where(take, depth, torch.ones_like(depth)))
        self.dist = self.dist + w * (m * m * self.acc_w + self.acc_wm2 - 2 * m * self.acc_wm)
        self.acc_w, self.acc_wm, self.acc_wm2 = self.acc_w + w, self.acc_wm + w * m, self.acc_wm2 + w * m * m
        self.median = torch.where(take & (transmittance > 0.5), depth, self.median)
        self.feat = self.feat + w[:, None] * feature[None]
        self.alpha = self.alpha + w
        self.normal = self.normal + w[:, None] * normal[None]
        self.depth_sum = self.depth_sum + w * depth
        self.transmittance = torch.where(take, transmittance * (1 - alpha), transmittance)

    def images(self, background: Optional[Tensor], height: int, width: int) -> dict[str, Tensor]:
        """The contract's outputs (and the final transmittance) as (H,W,·) images."""
        feat = self.feat
        if background is not None:
            feat = feat + self.transmittance[:, None] * background.to(torch.float64)[None]
        safe_alpha = torch.where(self.alpha > 0, self.alpha, torch.ones_like(self.alpha))
        depth = torch.where(self.alpha > 0, self.depth_sum / safe_alpha, torch.zeros_like(self.alpha))

        def image(t: Tensor) -> Tensor:
            return t.reshape(height, width, -1)

        return {
            "features": image(feat),
            "alpha": image(self.alpha),
            "normal": image(self.normal),
            "depth": image(depth),
            "median_depth": image(self.median),
            "distortion": image(self.dist),
            "transmittance": image(self.transmittance),
        }
