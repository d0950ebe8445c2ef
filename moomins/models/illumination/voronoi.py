"""Soft spherical Voronoi maps: the directional part of one near-field light probe.

A probe holds K sites s_m on the unit sphere with single-channel colours c_m. Its value along a
unit direction w is the soft Voronoi interpolation (Sario et al. 2025, ``REFERENCES.md``)

    SV(w) = sum_m softmax_m(kappa(r) <s_m, w>) c_m,

taken over the sites nearest to w; the sharpness kappa(r) falls from 1500 at roughness r = 0 to 0
at r = 1 (piecewise linear through the table below, sampled at 9 r).

Nearest-site lookup (the speed-critical approximation). Evaluating all K sites for every pixel
and probe is far too slow on a CPU, so, as SV itself does, each probe keeps a table: the sphere
is cut into the texels of a cube of ``resolution``² per face (the cube convention of
:mod:`~moomins.models.illumination.cubemap`) and every texel stores the indices of the
``sites_per_cell`` sites closest to the texel's centre direction. A direction w uses the sites of
its texel. This approximates "the k nearest sites of w" (it can differ for w near a texel border)
and truncates the softmax to those sites. Measured against the all-sites softmax (2048 Fibonacci
sites, random colours in [0, 1], 20k random directions; tested): with SV's k = 8 the error is at
most 0.006 (mean 4e-5) at kappa = 1500 and at most 0.03 (mean 7e-4) at kappa = 900; with k = 16
at most 2e-6 and 2e-4. At lower kappa the truncation is the method's definition (a local average
over the candidate sites, as in SV), not an error against it. The table is rebuilt without
gradient when the sites have moved (see :class:`~moomins.models.illumination.probes.NearField`);
between rebuilds gradients reach the directions and colours of the tabulated sites.
"""

from __future__ import annotations

import torch
from torch import Tensor

from moomins.models.illumination.cubemap import direction_to_face_uv, texel_centre_directions, texel_index

# kappa at roughness 9 r = 0, 1, ..., 9 (SV's table).
KAPPA_TABLE: tuple[float, ...] = (1500.0, 900.0, 320.0, 110.0, 38.4, 13.4, 4.7, 1.64, 0.57, 0.0)


def kappa_from_roughness(roughness: Tensor, table: Tensor) -> Tensor:
    """kappa(r): piecewise-linear interpolation of ``table`` (L,) at (L - 1) * clamp(r, 0, 1); same shape as r."""
    last = table.shape[0] - 1
    x = roughness.clamp(0.0, 1.0) * float(last)
    i0 = x.detach().floor().long().clamp(0, last - 1)
    t = x - i0.to(x.dtype)
    k0, k1 = table[i0], table[i0 + 1]
    return k0 + t * (k1 - k0)


def soft_voronoi_all_sites(directions: Tensor, sites: Tensor, colours: Tensor, kappa: Tensor) -> Tensor:
    """The exact soft Voronoi value over ALL sites (the reference the lookup approximates).

    Args:
        directions: (n, 3) unit. sites: (K, 3) unit. colours: (K,). kappa: (n,).

    Returns:
        (n,).
    """
    logits = kappa[:, None] * (directions @ sites.T)
    return torch.softmax(logits, dim=-1) @ colours


def cell_of_direction(directions: Tensor, resolution: int) -> Tensor:
    """Index (n,) of the lookup texel (face, row, column) that contains each direction (n, 3)."""
    face, uv = direction_to_face_uv(directions.detach())
    return texel_index(face, uv, resolution)


@torch.no_grad()
def build_site_lookup(sites: Tensor, resolution: int, sites_per_cell: int, chunk: int = 1 << 24) -> Tensor:
    """For every probe and lookup texel, the ``sites_per_cell`` sites nearest to the texel centre.

    Args:
        sites: (V, K, 3) unit site directions.
        resolution: texels per cube face side (C = 6 * resolution² texels).
        sites_per_cell: k <= K.
        chunk: the largest number of (texel, site) dot products formed at once (memory bound).

    Returns:
        (V, C, k) int32, each row sorted from nearest to farthest.
    """
    num_probes, num_sites, _ = sites.shape
    k = min(sites_per_cell, num_sites)
    centres = texel_centre_directions(resolution, dtype=sites.dtype, device=sites.device)
    table = torch.empty(num_probes, centres.shape[0], k, dtype=torch.int32, device=sites.device)
    rows = max(1, chunk // max(1, num_sites))
    for v in range(num_probes):
        for c0 in range(0, centres.shape[0], rows):
            scores = centres[c0 : c0 + rows] @ sites[v].T
            table[v, c0 : c0 + rows] = scores.topk(k, dim=-1).indices.to(torch.int32)
    return table


def _scatter_sum(values: Tensor, index: Tensor, size: int) -> Tensor:
    """(size,) sums of ``values`` by ``index`` (both flat, index int64): the gradient of a gather.
    ``scatter_add_`` adds in index order on the CPU (deterministic) and was measured 1.5x faster
    than ``index_add_`` on these half-million-entry scatters."""
    return values.new_zeros(size).scatter_add_(0, index, values)


class _BlendedSoftVoronoi(torch.autograd.Function):
    """sum_b w_b SV_b(w) over gathered candidate sites, with a hand-written backward.

    The same function as ``(weights * (softmax(kappa * <s, w>) . c)).sum(0)`` (softmax over the
    leading axis of the (k, B, n) candidates), written with in-place operations and a backward
    that reuses the forward's arrays: autograd's version of these few lines makes about twice as
    many passes over the candidates, and those passes are the cost of near-field shading on a CPU.
    """

    @staticmethod
    def forward(ctx, sites_xyz: Tensor, colours: Tensor, flat: Tensor, dirs: Tensor, kappa: Tensor,  # type: ignore[override]
                weights: Tensor) -> Tensor:
        k, b, n = flat.shape
        index = flat.reshape(-1)
        # Component-major gathers: three 1-D gathers are several times faster than one of rows.
        s = [sites_xyz[c].index_select(0, index).view(k, b, n) for c in range(3)]
        dot = s[0] * dirs[0]
        dot.addcmul_(s[1], dirs[1])
        dot.addcmul_(s[2], dirs[2])
        p = dot * kappa
        p -= p.amax(dim=0, keepdim=True)
        p.exp_()
        p /= p.sum(dim=0, keepdim=True)
        col = colours.index_select(0, index).view(k, b, n)
        per_probe = (p * col).sum(dim=0)
        ctx.save_for_backward(flat, dirs, kappa, weights, dot, p, col, per_probe, *s)
        ctx.num_sites = sites_xyz.shape[1]
        return (weights * per_probe).sum(dim=0)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        flat, dirs, kappa, weights, dot, p, col, per_probe, *s = ctx.saved_tensors
        need_sites, need_colours, _, need_dirs, need_kappa, need_weights = ctx.needs_input_grad
        index = flat.reshape(-1).long()
        grad_sites = grad_colours = grad_dirs = grad_kappa = grad_weights = None
        if need_weights:
            grad_weights = per_probe * grad
        # d out / d logit_m = w_b p_m (c_m - SV_b) for the candidates m of probe b
        p_w = p * (weights * grad)
        if need_colours:
            grad_colours = _scatter_sum(p_w.reshape(-1), index, ctx.num_sites)
        if need_sites or need_dirs or need_kappa:
            grad_logits = (col - per_probe).mul_(p_w)
            if need_kappa:
                grad_kappa = (grad_logits * dot).sum(dim=(0, 1))
            grad_dot = grad_logits.mul_(kappa)
            if need_dirs:
                grad_dirs = torch.stack([(grad_dot * s[c]).sum(dim=(0, 1)) for c in range(3)])
            if need_sites:
                grad_sites = torch.stack(
                    [_scatter_sum((grad_dot * dirs[c]).reshape(-1), index, ctx.num_sites) for c in range(3)])
        return grad_sites, grad_colours, None, grad_dirs, grad_kappa, grad_weights


def blended_soft_voronoi(sites_xyz: Tensor, colours: Tensor, flat: Tensor, dirs: Tensor, kappa: Tensor,
                         weights: Tensor) -> Tensor:
    """Soft Voronoi values over gathered candidate sites, one per (probe, pixel), blended over the probes.

    Args:
        sites_xyz: (3, M) unit site directions of all probes, component-major (M = V * K).
        colours: (M,) site intensities.
        flat: (k, B, n) int32 or int64 indices into M: the k candidate sites of each probe and pixel.
        dirs: (3, n) unit directions w, component-major.
        kappa: (n,) softmax sharpness.
        weights: (B, n) each probe's blend weight at each pixel.

    Returns:
        (n,): sum_b weights_b sum_m softmax_m(kappa <s_m, w>) c_m over probe b's k candidates.
    """
    return _BlendedSoftVoronoi.apply(sites_xyz, colours, flat, dirs, kappa, weights)


class _UnitSites(torch.autograd.Function):
    """The site directions normalised to the unit sphere (F.normalize), component-major: the (3, M)
    planes that the candidate gathers read. The sites are held component-major in memory
    (:class:`~moomins.models.illumination.probes.NearField`), so this is a few passes over three
    contiguous planes each way, where F.normalize and a transpose made about three times as many."""

    @staticmethod
    def forward(ctx, sites: Tensor) -> Tensor:  # type: ignore[override]
        x, y, z = planes = sites.permute(2, 0, 1).reshape(3, -1)
        # F.normalize: x / max(|x|, 1e-12)
        norm = (x * x).addcmul_(y, y).addcmul_(z, z).sqrt_().clamp_min_(1e-12)
        unit = planes / norm
        ctx.save_for_backward(unit, norm)
        ctx.shape = sites.shape
        return unit

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        unit, norm = ctx.saved_tensors
        # d(x / |x|) = (g - u <u, g>) / |x|
        along = (unit[0] * grad[0]).addcmul_(unit[1], grad[1]).addcmul_(unit[2], grad[2])
        grad_planes = (grad - unit * along).div_(norm)
        v, k, _ = ctx.shape
        return grad_planes.view(3, v, k).permute(1, 2, 0)


def unit_sites_component_major(sites: Tensor) -> Tensor:
    """(3, V * K): the sites (V, K, 3) normalised to unit length (F.normalize), component-major."""
    return _UnitSites.apply(sites)
