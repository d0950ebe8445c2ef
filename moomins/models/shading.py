"""Deferred shading of one rasterisation: diffuse albedo plus single-channel specular light.

Reflection-based Spherical Voronoi shading (Sario et al. 2025; MooMIns Sec. 3.1 and 4.4,
``REFERENCES.md``): one geometry pass gives per pixel albedo, roughness, position, alpha and
normal; the pixel colour is albedo + c_spec (no Fresnel term), with c_spec read from the
illumination U along the reflected view direction, computed only where alpha > 0.05.

Everything is in the camera frame (the camera sits at the identity and the light is fixed to the
scene). The G-buffer follows the rasterizer contract (:mod:`moomins.rasterizers.base`): albedo
and roughness are premultiplied (sum_k w_k f_k, rendered WITHOUT background), ``normal`` is the
un-normalised alpha-weighted sum and ``depth`` the alpha-normalised expected depth. The shader
returns the premultiplied colour C_pre = albedo_pre + alpha * c_spec, so that compositing over a
background stays one line (:func:`composite`) and the masked render of Eqs. 2-3
(:mod:`moomins.masking`) can be formed from C_pre and alpha.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moomins.errors import ConfigError
from moomins.models.illumination import Illumination
from moomins.pixel_domain import PixelDomain, gather_rows, pixel_rays

ALPHA_SHADE_MIN = 0.05  # SV shades only where the accumulated opacity exceeds this


def reflected_direction(towards_camera: Tensor, normal: Tensor) -> Tensor:
    """w_o = normalise(2 (ω·n) n − ω) for unit ω (n, 3) towards the camera and unit normals n (n, 3)."""
    cos = (towards_camera * normal).sum(-1, keepdim=True)
    return F.normalize(2.0 * cos * normal - towards_camera, dim=-1)


def composite(c_pre: Tensor, alpha: Tensor, background: Tensor) -> Tensor:
    """The image C_pre + (1 − α) · bg for premultiplied colour (H, W, C), alpha (H, W, 1), background (C,)."""
    return c_pre + (1.0 - alpha) * background.to(c_pre.dtype)


class DeferredShader(nn.Module):
    """Shade the G-buffer of one rasterisation with the scene illumination.

    Args:
        illumination: U; None behaves as an illumination with both parts off (no specular).
        alpha_threshold: shade only pixels with alpha > this (0.05, as SV).
    """

    def __init__(self, illumination: Optional[Illumination] = None, alpha_threshold: float = ALPHA_SHADE_MIN) -> None:
        super().__init__()
        self.illumination = illumination
        self.alpha_threshold = float(alpha_threshold)

    def lit(self, diffuse_only: bool) -> bool:
        """Whether a shading adds specular light: not in the diffuse warm-up, and some light is on."""
        light = self.illumination
        return not diffuse_only and light is not None and (light.far is not None or light.near is not None)

    def forward(
        self,
        albedo_pre: Tensor,
        roughness_pre: Tensor,
        alpha: Tensor,
        normal: Tensor,
        depth: Tensor,
        K: Tensor,
        diffuse_only: bool = False,
    ) -> dict[str, Tensor]:
        """Shade one G-buffer.

        Args:
            albedo_pre: (H, W, C) rasterized sum w·albedo, without background (C = 1 or 3).
            roughness_pre: (H, W, 1) rasterized sum w·roughness.
            alpha: (H, W, 1) accumulated opacity.
            normal: (H, W, 3) un-normalised alpha-weighted camera-frame normal.
            depth: (H, W, 1) alpha-normalised expected depth.
            K: (3, 3) OpenCV intrinsics.
            diffuse_only: the warm-up (SV's first 700 steps): return albedo_pre, touch no light.

        Returns:
            dict with ``color`` (H, W, C) premultiplied C_pre = albedo_pre + α c_spec (the
            single-channel c_spec added to every channel), ``specular`` (H, W, 1) c_spec (0 where
            unshaded) and ``mask`` (H, W) bool, the shaded pixels α > threshold.
        """
        height, width = alpha.shape[:2]
        for name, t, ch in (("roughness_pre", roughness_pre, 1), ("alpha", alpha, 1), ("normal", normal, 3),
                            ("depth", depth, 1)):
            if tuple(t.shape) != (height, width, ch):
                raise ConfigError(f"shading: {name} must have shape {(height, width, ch)}, got {tuple(t.shape)}")
        if albedo_pre.dim() != 3 or tuple(albedo_pre.shape[:2]) != (height, width):
            raise ConfigError(f"shading: albedo_pre must have shape ({height}, {width}, C), got {tuple(albedo_pre.shape)}")
        if not self.lit(diffuse_only):
            mask = alpha.detach()[..., 0] > self.alpha_threshold
            return {"color": albedo_pre, "specular": alpha.new_zeros(height, width, 1), "mask": mask}
        domain = PixelDomain.everywhere(height, width, alpha.device)
        out = self.shade_pixels(domain, *(domain.gather(t) for t in (albedo_pre, roughness_pre, alpha, normal, depth)),
                                K=K, diffuse_only=diffuse_only)
        return {"color": domain.scatter(out["color"]), "specular": domain.scatter(out["specular"]),
                "mask": out["mask"].reshape(height, width)}

    def shade_pixels(
        self,
        domain: PixelDomain,
        albedo_pre: Tensor,
        roughness_pre: Tensor,
        alpha: Tensor,
        normal: Tensor,
        depth: Tensor,
        K: Tensor,
        diffuse_only: bool = False,
    ) -> dict[str, Tensor]:
        """:meth:`forward` on the pixels of ``domain``: the G-buffer as arrays (n, C), (n, 1), (n, 1),
        (n, 3), (n, 1) in its order; returns ``color`` (n, C), ``specular`` (n, 1), ``mask`` (n,)."""
        mask = alpha.detach()[:, 0] > self.alpha_threshold
        if not self.lit(diffuse_only):
            return {"color": albedo_pre, "specular": alpha.new_zeros(alpha.shape[0], 1), "mask": mask}
        # Gather the shaded pixels first: no position, direction or light lookup is computed
        # anywhere else, so garbage (even NaN) in unshaded pixels cannot leak into the result.
        idx = torch.nonzero(mask).squeeze(-1)
        a, z, rough_pre, n_pre = gather_rows(torch.cat([alpha, depth, roughness_pre, normal], dim=1), idx).split(
            (1, 1, 1, 3), dim=1)
        rays = pixel_rays(K.to(depth.dtype), domain.index.index_select(0, idx), domain.height, domain.width)
        points = z * rays
        towards_camera = F.normalize(-points, dim=-1)
        w_o = reflected_direction(towards_camera, F.normalize(n_pre, dim=-1))
        c_spec = self.illumination.specular(points, w_o, (rough_pre / a).clamp(0.0, 1.0))
        zeros = alpha.new_zeros(alpha.shape[0], 1)
        specular = zeros.index_put((idx,), c_spec)
        return {"color": albedo_pre + zeros.index_put((idx,), a * c_spec), "specular": specular, "mask": mask}
