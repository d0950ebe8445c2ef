"""The "gsplat" backend: ``gsplat.rasterization_2dgs`` (CUDA only) behind the moomins contract.

Mapping onto the contract (``base.py``):
    K        gsplat evaluates pixel centres at (u + 0.5, v + 0.5); moomins' centre of pixel (u, v)
             is (u, v). The backend passes K with c_x, c_y + 0.5, so the same pixel sees the same
             ray; reported centres are shifted back.
    features render_mode "RGB+ED" with per-camera colours [1, N, D]; the background is
             composited by gsplat as T_final * background.
    alpha, normal  as the contract (gsplat's normals face the camera and are alpha-weighted sums).
    means2d  a leaf (M,2) of NDC centres. gsplat's densification tensor ``gradient_2dgs`` gets
             the pixel-space gradient; a hook writes it, times (W/2, H/2), into ``means2d.grad``,
             so tau = 0.0002 means what it means in 2DGS. (``means2d`` is not otherwise part of the
             graph: read its ``.grad`` after ``backward()``; ``torch.autograd.grad`` cannot see it.)
    visible  gsplat's radii > 0.

What gsplat defines differently (REFERENCES.md; its issue #863), so results differ from the
torch/cpu backends and the parity test compares only what both define (features, alpha,
normal where the 3D term dominates, visibility):
    - depth is the alpha-normalised expected CENTRE depth, not the ray-splat intersection depth;
    - median_depth is the centre depth of the last pair with incoming T > 0.5;
    - distortion is an L1 form in raw (not NDC) centre depth, 2 sum_{j<i} w_i w_j (d_i - d_j);
    - alpha is clamped at 0.999 (2DGS: 0.99) and a pixel stops when T (1 - alpha) <= 1e-4;
    - there is no near-plane test per intersection (surfels are culled by centre depth only);
    - footprints are cut by a 3-sigma screen radius (not the opacity-aware 1/255 contour);
    - the densification gradient flows through the ray transform only, not through the
      low-pass term's centre (the contract's means2d includes both).
"""

from __future__ import annotations

import importlib
from typing import Any, Optional

import torch
from torch import Tensor

from moomins.errors import BackendUnavailableError
from moomins.rasterizers.base import (
    RasterInputs,
    RasterMeta,
    RasterOutput,
    check_inputs,
    functional,
    ndc_from_pixels,
)
from moomins.registry import RASTERIZERS

_UNAVAILABLE = ("rasterizer 'gsplat' cannot run here: {why}. Use rasterizer=torch (exact, CPU "
                "and GPU), or install gsplat>=1.5 (pip install 'moomins[cuda]') on a CUDA machine.")


def gsplat_unavailable_reason() -> Optional[str]:
    """None when the gsplat backend can run, else why not (one short phrase)."""
    if not torch.cuda.is_available():
        return "no CUDA device is available"
    try:
        importlib.import_module("gsplat")
    except Exception as error:  # ImportError, or a broken CUDA extension
        return f"gsplat does not import ({error.__class__.__name__}: {error})"
    return None


@RASTERIZERS.register("gsplat")
@functional
def rasterize_gsplat(inputs: RasterInputs) -> RasterOutput:
    """Rasterise with ``gsplat.rasterization_2dgs`` (see the module docstring for the mapping)."""
    why = gsplat_unavailable_reason()
    if why is None and not inputs.means.is_cuda:
        why = f"the inputs are on {inputs.means.device}, not on a CUDA device"
    if why is not None:
        raise BackendUnavailableError(_UNAVAILABLE.format(why=why))
    check_inputs(inputs)
    gsplat = importlib.import_module("gsplat")
    return _rasterize(gsplat.rasterization_2dgs, inputs)


def _rasterize(raster_fn: Any, inputs: RasterInputs) -> RasterOutput:
    """The mapping itself, with gsplat's function passed in (so it can be tested without CUDA)."""
    means, quats, scales, opacities, features, K = (
        inputs.means, inputs.quats, inputs.scales, inputs.opacities, inputs.features, inputs.K)
    width, height, background = int(inputs.width), int(inputs.height), inputs.background
    near, far = inputs.near, inputs.far
    dtype = torch.float32  # gsplat's kernels are float32
    n_feat = features.shape[1]
    ks = K.to(dtype).clone()
    ks[0, 2] += 0.5  # gsplat's pixel (u, v) centre is at u + 0.5
    ks[1, 2] += 0.5
    scales3 = torch.cat([scales.to(dtype), torch.ones_like(scales[:, :1], dtype=dtype)], 1)  # 3rd unused
    viewmats = torch.eye(4, dtype=dtype, device=means.device)[None]
    colors, alphas, normals, _, distort, median, info = raster_fn(  # info: gsplat's meta dict
        means.to(dtype), quats.to(dtype), scales3, opacities.to(dtype), features.to(dtype)[None],
        viewmats, ks[None], width, height, near_plane=near, far_plane=far, render_mode="RGB+ED",
        distloss=True, backgrounds=None if background is None else background.to(dtype)[None],
    )
    centers = info["means2d"][0].detach() - 0.5  # back to moomins' pixel-centre convention
    means2d = ndc_from_pixels(centers, width, height).detach().requires_grad_(True)
    densify = info["gradient_2dgs"]
    half = torch.tensor([width / 2.0, height / 2.0], dtype=dtype, device=means.device)

    def to_means2d(grad: Tensor) -> None:
        ndc_grad = grad.reshape(-1, 2)[: means2d.shape[0]] * half
        means2d.grad = ndc_grad if means2d.grad is None else means2d.grad + ndc_grad

    if densify.requires_grad:
        densify.register_hook(to_means2d)
    radii = info["radii"][0]
    visible = (radii > 0).all(-1) if radii.dim() == 2 else radii > 0
    tiles = info.get("tiles_per_gauss")
    tile = int(info.get("tile_size", 16))
    n_pairs = int(tiles.sum()) * tile * tile if tiles is not None else 0
    return RasterOutput(
        features=colors[0, ..., :n_feat],
        alpha=alphas[0],
        normal=normals[0],
        depth=colors[0, ..., n_feat:n_feat + 1],
        median_depth=median[0],
        distortion=distort[0] if distort is not None else torch.zeros_like(alphas[0]),
        means2d=means2d,
        visible=visible,
        meta=RasterMeta(centers=centers, depths=info["depths"][0].detach(), n_pairs=n_pairs,
                        backend="gsplat", extras={"radii": radii}),
    )


__all__ = ["rasterize_gsplat", "gsplat_unavailable_reason"]
