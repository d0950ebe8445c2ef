"""The "torch" backend: an exact 2DGS rasterizer in plain torch, fast on CPU, unchanged on CUDA.

Pipeline (each step its own module):
    1. ``projection.project_surfels``: ray transforms, camera-facing normals, centres, footprint
       boxes, visibility, depth order (shared with every backend; autograd).
    2. ``binning.bin_surfels``: per 4x4 tile the surfels whose exact footprint reaches it,
       in compositing order (no autograd; integer work).
    3. ``composite``: front-to-back compositing in (tiles x list block x tile pixels)
       blocks (the pair math is ``pairs``) with a custom backward (``composite_backward``)
       that recomputes each block instead of storing pairs; ``parallel`` runs chunks of tiles
       on CPU threads.

The per-surfel parameters handed to step 3 (the homogeneous-plane intersection written about
the projected centre, see ``pairs``) are built here with autograd, so gradients reach
means, quats, scales, opacities, features, the background and ``means2d`` through ordinary torch.

Memory: the blocks in flight hold at most ``memory_budget_mb`` worth of per-pair temporaries
(shared by the CPU worker threads, see ``parallel``); what the forward keeps for the
backward is per pixel and per (surfel, tile) entry, never per pair.

Threads: on CPU, chunks of tiles run on ``torch.get_num_threads()`` worker threads with torch's
intra-op threads set to 1 for the duration of the call (see ``parallel`` for why).
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from torch import Tensor

from moomins.rasterizers.base import RasterInputs, RasterMeta, RasterOutput, check_inputs, functional
from moomins.rasterizers.projection import ProjectedSurfels, project_surfels
from moomins.rasterizers.torch.binning import TileBins, bin_surfels
from moomins.rasterizers.torch.parallel import ChunkWorkers, IntraOpGate
from moomins.rasterizers.torch.composite import CompositeResult, Schedule, composite_forward
from moomins.rasterizers.torch.composite_backward import composite_backward
from moomins.rasterizers.torch.pairs import N_GEO, dummy_geo_row
from moomins.registry import RASTERIZERS

DEFAULT_TILE = 4
DEFAULT_BLOCK = 16
DEFAULT_MEMORY_BUDGET_MB = 32.0  # shared by the CPU workers: ~16 MB each on 2 threads
# Per-pair buffers of a backward block (the workspace of ``composite``: 19 planes + a 7-plane stack).
_TEMPORARIES_PER_PAIR = 28


@RASTERIZERS.register("torch")
@functional
def rasterize_torch(
    inputs: RasterInputs,
    *,
    tile: int = DEFAULT_TILE,
    block: int = DEFAULT_BLOCK,
    memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB,
    workers: Optional[int] = None,
) -> RasterOutput:
    """Rasterise camera-frame surfels (the contract of ``base.py``).

    Extra keyword-only knobs: ``tile`` (tile side in pixels), ``block`` (list entries per step),
    ``memory_budget_mb`` (bound on the per-pair working memory in flight, forward or backward),
    ``workers`` (CPU threads for chunks of tiles; default ``torch.get_num_threads()``).
    """
    check_inputs(inputs)
    width, height = int(inputs.width), int(inputs.height)
    near, far, K, background = inputs.near, inputs.far, inputs.K, inputs.background
    n_workers = workers
    dtype = inputs.means.dtype
    itemsize = torch.finfo(dtype).bits // 8
    bg = background.to(dtype) if background is not None else None
    report: dict[str, int] = {}  # filled by the forward pass: n_pairs
    # The projection's autograd backward runs between these gates with one intra-op thread.
    gate = IntraOpGate(inputs.means.device)
    means, quats, scales, opacities, features = gate.inputs(
        inputs.means, inputs.quats, inputs.scales, inputs.opacities, inputs.features)
    with ChunkWorkers(means.device, n_workers) as workers:
        proj = project_surfels(means, quats, scales, opacities, K, width, height, near, far)
        gate.watch(proj.means2d)
        geo = _geo_params(proj)
        vals = torch.cat([features.to(dtype), proj.normals], 1)
        vals = torch.cat([vals, vals.new_zeros(1, vals.shape[1])], 0)  # the dummy surfel's row
        geo, vals = gate.outputs(geo, vals)
        bins = bin_surfels(proj, width, height, tile, workers)
        # The budget is shared by the workers (each holds one block's buffers at a time).
        per_worker = memory_budget_mb / workers.workers
        pairs_per_block = max(1, int(per_worker * 2**20 / (_TEMPORARIES_PER_PAIR * itemsize)))
        # A block is at least one tile; below that, the list step shrinks to fit the budget.
        block = max(1, min(block, pairs_per_block // (tile * tile)))
        setup = (width, height, near, far, block, pairs_per_block, features.shape[1], workers.workers)
        outs = _Composite.apply(geo, vals, bg, bins, setup, report, workers)
    feat, alpha, normal, depth, median, distortion = outs
    return RasterOutput(
        features=feat, alpha=alpha, normal=normal, depth=depth, median_depth=median,
        distortion=distortion, means2d=proj.means2d, visible=proj.visible,
        meta=RasterMeta(centers=proj.centers.detach(), depths=proj.depths.detach(),
                        n_pairs=report["n_pairs"], backend="torch",
                        extras={"n_entries": bins.n_entries, "tile": tile}),
    )


def _geo_params(proj: ProjectedSurfels) -> Tensor:
    """(M+1, N_GEO) per-surfel parameters (``pairs.GEO_COLUMNS``) plus the dummy row."""
    ray = proj.ray_transforms
    tu, tv, tw = ray[:, 0], ray[:, 1], ray[:, 2]
    col_x = torch.linalg.cross(tv, tw, dim=-1)  # dq/dx
    col_y = torch.linalg.cross(tw, tu, dim=-1)  # dq/dy
    det = (tw * torch.linalg.cross(tu, tv, dim=-1)).sum(-1)
    visible = proj.visible
    # Invisible surfels are never binned; give them harmless values so that no inf/NaN can
    # reach autograd through them (torch.where passes zero gradient to the unused branch).
    zc = torch.where(visible, tw[:, 2], torch.ones_like(tw[:, 2]))
    plane = torch.stack([col_x[:, 0], col_y[:, 0], col_x[:, 1], col_y[:, 1], col_x[:, 2],
                         col_y[:, 2], det / zc], 1)
    # q is homogeneous: scale it (and det, which divides by q_z) to at most 1 per surfel, so the
    # compositing's clamped 1/q_z can never overflow. The outputs do not depend on this scale.
    norm = plane.detach().abs().amax(1).clamp_min(torch.finfo(ray.dtype).tiny)
    plane = plane / norm[:, None]
    geo = torch.cat([plane, torch.stack([det / norm, proj.centers[:, 0], proj.centers[:, 1], zc,
                                         proj.opacities.to(ray.dtype)], 1)], 1)
    dummy = dummy_geo_row(ray.dtype, ray.device)
    geo = torch.where(visible[:, None], geo, dummy)
    return torch.cat([geo, dummy], 0)


class _Composite(torch.autograd.Function):
    """Per-pixel outputs from per-surfel parameters; backward recomputes (see ``composite``)."""

    @staticmethod
    def forward(ctx: Any, geo: Tensor, vals: Tensor, background: Optional[Tensor], bins: TileBins,
                setup: tuple, report: dict, workers: ChunkWorkers) -> tuple[Tensor, ...]:
        width, height, near, far, block, pairs_per_block, n_feat, _ = setup
        res, schedule = composite_forward(geo, vals, bins, near, far, block, pairs_per_block, workers)
        report["n_pairs"] = res.n_pairs
        ctx.save_for_backward(geo, vals, background)
        ctx.state = (bins, res, schedule, setup)
        image = lambda x, fill=0.0: _to_image(x, schedule, bins, width, height, fill)  # noqa: E731
        t_final = image(res.t_final[..., None], 1.0)
        alpha = image(res.alpha[..., None])
        feat = image(res.values[..., :n_feat])
        if background is not None:
            feat = feat + t_final * background
        normal = image(res.values[..., n_feat:n_feat + 3])
        has = res.alpha > 0
        depth_px = torch.where(has, res.depth_sum / torch.where(has, res.alpha, 1.0), 0.0)
        depth = image(depth_px[..., None])
        median = image(res.median[..., None])
        distortion = image((res.alpha * res.ndc_m2)[..., None])
        ctx.t_final_image = t_final
        return feat, alpha, normal, depth, median, distortion

    @staticmethod
    def backward(ctx: Any, g_feat: Tensor, g_alpha: Tensor, g_normal: Tensor, g_depth: Tensor,
                 g_median: Tensor, g_dist: Tensor) -> tuple[Optional[Tensor], ...]:
        geo, vals, background = ctx.saved_tensors
        bins, res, schedule, setup = ctx.state
        width, height, near, far, block, _, n_feat, n_workers = setup
        with ChunkWorkers(geo.device, n_workers) as workers:

            def tiles(img: Optional[Tensor], channels: int) -> Tensor:
                if img is None:
                    return torch.zeros(schedule.tiles.shape[0], bins.tile ** 2, channels,
                                       dtype=geo.dtype, device=geo.device)
                return _from_image(img, schedule, bins)

            g_f = tiles(g_feat, n_feat)
            g_n = tiles(g_normal, 3)
            grads = {
                "values": torch.cat([g_f, g_n], -1),
                "alpha": tiles(g_alpha, 1)[..., 0],
                "depth": tiles(g_depth, 1)[..., 0],
                "median": tiles(g_median, 1)[..., 0],
                "distortion": tiles(g_dist, 1)[..., 0],
            }
            coef = (g_f * background).sum(-1) if background is not None else None
            grad_geo, grad_vals = composite_backward(geo, vals, bins, schedule, res, grads, coef,
                                                     near, far, block, workers)
            grad_bg = None
            if background is not None and ctx.needs_input_grad[2] and g_feat is not None:
                grad_bg = (ctx.t_final_image * g_feat).sum((0, 1))
            return grad_geo, grad_vals, grad_bg, None, None, None, None


def _to_image(x: Tensor, schedule: Schedule, bins: TileBins, width: int, height: int,
              fill: float) -> Tensor:
    """(K,P,C) per non-empty tile pixel → (H,W,C), ``fill`` where no tile has surfels."""
    t = bins.tile
    full = torch.full((bins.tiles_x * bins.tiles_y, t * t, x.shape[-1]), fill, dtype=x.dtype,
                      device=x.device)
    full[schedule.tiles] = x
    img = full.view(bins.tiles_y, bins.tiles_x, t, t, -1).permute(0, 2, 1, 3, 4)
    return img.reshape(bins.tiles_y * t, bins.tiles_x * t, -1)[:height, :width].contiguous()


def _from_image(img: Tensor, schedule: Schedule, bins: TileBins) -> Tensor:
    """(H,W,C) → (K,P,C) for the non-empty tiles (zero outside the image)."""
    t = bins.tile
    h, w = img.shape[:2]
    padded = img.new_zeros(bins.tiles_y * t, bins.tiles_x * t, img.shape[-1])
    padded[:h, :w] = img
    tiles = padded.view(bins.tiles_y, t, bins.tiles_x, t, -1).permute(0, 2, 1, 3, 4)
    return tiles.reshape(bins.tiles_x * bins.tiles_y, t * t, -1)[schedule.tiles]


__all__ = ["rasterize_torch", "DEFAULT_TILE", "DEFAULT_BLOCK", "DEFAULT_MEMORY_BUDGET_MB",
           "N_GEO", "CompositeResult"]
