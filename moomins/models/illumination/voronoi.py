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


class _SoftVoronoiGathered(torch.autograd.Function):
    """Soft Voronoi values of gathered candidate sites with a hand-written backward.

    The same function as ``softmax(kappa * <s, w>) . c`` over the leading axis, written with
    in-place operations and a recomputing backward: autograd's version of these few lines makes
    about twice as many passes over the (k, B, n) candidates, and those passes are the cost of
    near-field shading on a CPU.
    """

    @staticmethod
    def forward(ctx, sites_xyz: Tensor, colours: Tensor, flat: Tensor, dirs: Tensor, kappa: Tensor) -> Tensor:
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
        value = (p * col).sum(dim=0)
        ctx.save_for_backward(flat, dirs, kappa, dot, p, col, value, *s)
        ctx.num_sites = sites_xyz.shape[1]
        return value

    @staticmethod
    def backward(ctx, grad: Tensor):
        flat, dirs, kappa, dot, p, col, value, *s = ctx.saved_tensors
        need_sites, need_colours, _, need_dirs, need_kappa = ctx.needs_input_grad
        index = flat.reshape(-1)
        grad_sites = grad_colours = grad_dirs = grad_kappa = None
        if need_colours:
            grad_colours = dot.new_zeros(ctx.num_sites).index_add_(0, index, (p * grad).reshape(-1))
        if need_sites or need_dirs or need_kappa:
            # d value / d logit_m = p_m (c_m - value)
            grad_logits = (col - value).mul_(p).mul_(grad)
            if need_kappa:
                grad_kappa = (grad_logits * dot).sum(dim=(0, 1))
            grad_dot = grad_logits.mul_(kappa)
            if need_dirs:
                grad_dirs = torch.stack([(grad_dot * s[c]).sum(dim=(0, 1)) for c in range(3)])
            if need_sites:
                grad_sites = torch.stack(
                    [dot.new_zeros(ctx.num_sites).index_add_(0, index, (grad_dot * dirs[c]).reshape(-1)) for c in range(3)]
                )
        return grad_sites, grad_colours, None, grad_dirs, grad_kappa


def soft_voronoi_gathered(sites_xyz: Tensor, colours: Tensor, flat: Tensor, dirs: Tensor, kappa: Tensor) -> Tensor:
    """Soft Voronoi values over gathered candidate sites, one per (probe, pixel).

    Args:
        sites_xyz: (3, M) unit site directions of all probes, component-major (M = V * K).
        colours: (M,) site intensities.
        flat: (k, B, n) int32 or int64 indices into M: the k candidate sites of each probe and pixel.
        dirs: (3, n) unit directions w, component-major.
        kappa: (n,) softmax sharpness.

    Returns:
        (B, n): sum_m softmax_m(kappa <s_m, w>) c_m over the k candidates (softmax over axis 0).
    """
    return _SoftVoronoiGathered.apply(sites_xyz, colours, flat, dirs, kappa)
