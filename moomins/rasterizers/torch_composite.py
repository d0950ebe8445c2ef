"""Front-to-back compositing of binned surfels in vectorised torch, with a recomputing backward.

Work is laid out as blocks of shape (n, L, P): n tiles of P = t*t pixels against the next L
entries of each tile's list (padded with a dummy surfel of opacity 0). Blocks advance through
the lists front to back with the per-pixel state (transmittance, running sums) carried between
them; a tile leaves the loop once its list ends or all its pixels have stopped. Tiles are taken
in chunks of at most ``pairs_per_block`` pairs, which bounds the working memory.

How the transmittance stop is reproduced without a per-pixel loop: with f_k = 1 - alpha_k for a
contributing pair and 1 otherwise, the inclusive product T_incl = T_start * cumprod(f) is
non-increasing along the list, so "no pair with T (1 - alpha) < 1e-4 has occurred yet, including
this one" is exactly T_incl >= 1e-4. Pairs failing it get weight 0, and a pixel whose block ends
below 1e-4 is marked stopped (its running T is set to 0, so later blocks keep nothing).

The per-surfel parameters (``geo`` rows, see :data:`GEO_ROWS`) are the homogeneous-plane
intersection written about the projected centre c: with (x', y') = (x, y) - c,
    q_x = A00 x' + A01 y',  q_y = A10 x' + A11 y',  q_z = qzc + A20 x' + A21 y',
where A's columns are T_v x T_w and T_w x T_u and qzc = det(M) / z_c (q at the centre is
(0, 0, det/z_c)); then u = q_x/q_z, v = q_y/q_z and the intersection depth is det(M)/q_z. This is
algebraically the 2DGS definition; centring removes the cancellation of large pixel coordinates.
Grazing pairs (rho_3d >= 1e4) need no special case: rho_3d stays finite (1/q_z is clamped) and
such a pair either takes rho_2d or has alpha = 0, exactly as with rho_3d = inf.

The backward recomputes each block (nothing per pair is stored) and walks the blocks back to
front, carrying the suffix sum S_k = sum_{j>k} w_j g_j + T_final b of every pixel, where g_j is
dL/dw_j; then dL/dalpha_k = T_k g_k - S_k / (1 - alpha_k) (the 2DGS recursion).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from moomins.rasterizers.base import ALPHA_MAX, ALPHA_MIN, MEDIAN_T, T_STOP
from moomins.rasterizers.torch_binning import TileBins

GEO_ROWS = ("A00", "A01", "A10", "A11", "A20", "A21", "qzc", "det", "cx", "cy", "zc", "opacity")
N_GEO = len(GEO_ROWS)
_RQ_CLAMP = 1e30  # bound on |1/q_z|: keeps grazing pairs finite (their rho_3d is then huge)


@dataclass
class Schedule:
    """The blocks the forward pass evaluated, replayed (reversed) by the backward pass.

    tiles (K,) int64: the non-empty tile ids; all per-pixel state is indexed by position in it.
    blocks: (positions (n,) int64 into ``tiles``, list start, transmittance at block start (n,P)).
    """

    tiles: Tensor
    blocks: list[tuple[Tensor, int, Tensor]]


def dummy_geo_column(dtype: torch.dtype, device: torch.device) -> Tensor:
    """(N_GEO,1) parameters of the padding surfel: opacity 0, so it never contributes."""
    column = torch.zeros(N_GEO, 1, dtype=dtype, device=device)
    column[GEO_ROWS.index("qzc")] = 1.0
    column[GEO_ROWS.index("zc")] = 1.0
    return column


class _Pairs:
    """Per-pair quantities of one block, each (n, L, P) unless noted."""

    def __init__(self, geo_e: Tensor, x0c: Tensor, y0c: Tensor, tile: int, near: float,
                 keep_all: bool) -> None:
        a00, a01, a10, a11, a20, a21, qzc, det, _, _, zc, opac = geo_e.unbind(0)
        n, length = x0c.shape
        offs = torch.arange(tile, dtype=geo_e.dtype, device=geo_e.device)
        xo = x0c[..., None] + offs  # (n, L, t): x - c_x along the tile row
        yo = y0c[..., None] + offs

        def plane(ax: Tensor, ay: Tensor, base: Optional[Tensor] = None) -> Tensor:
            xpart = ax[..., None] * xo if base is None else torch.addcmul(base[..., None], ax[..., None], xo)
            return (xpart[:, :, None, :] + (ay[..., None] * yo)[:, :, :, None]).view(n, length, -1)

        qx, qy, qz = plane(a00, a01), plane(a10, a11), plane(a20, a21, qzc)
        rq = torch.reciprocal(qz).clamp_(-_RQ_CLAMP, _RQ_CLAMP)
        u, v = qx * rq, qy * rq
        rho3 = torch.addcmul(u * u, v, v)
        xo2, yo2 = 2.0 * xo * xo, 2.0 * yo * yo
        rho2 = (xo2[:, :, None, :] + yo2[:, :, :, None]).view(n, length, -1)
        use3 = rho3 <= rho2
        gauss = torch.exp(torch.minimum(rho3, rho2).mul_(-0.5))
        o_gauss = gauss * opac[..., None]
        alpha = o_gauss.clamp_max(ALPHA_MAX)
        z3 = rq * det[..., None]
        z = torch.where(use3, z3, zc[..., None])
        contrib = (alpha >= ALPHA_MIN) & (z >= near)
        self.alpha = alpha * contrib  # alpha of contributing pairs, 0 elsewhere
        self.z = z
        if keep_all:  # what the backward needs besides alpha and z
            self.contrib, self.use3, self.gauss, self.o_gauss = contrib, use3, gauss, o_gauss
            self.rq, self.u, self.v, self.rho3, self.z3 = rq, u, v, rho3, z3


class _Block:
    """Gathers one block's entries: surfel ids, parameters and tile-relative centre offsets."""

    def __init__(self, bins: TileBins, tiles: Tensor, start: int, length: int, geo: Tensor,
                 dummy: int) -> None:
        pos = torch.arange(start, start + length, device=tiles.device)
        counts, offsets = bins.counts[tiles], bins.offsets[tiles]
        valid = pos[None, :] < counts[:, None]
        entry = (offsets[:, None] + pos[None, :]).clamp_max(max(bins.n_entries - 1, 0))
        ids = bins.surfel_ids[entry] if bins.n_entries else torch.zeros_like(entry)
        self.ids = torch.where(valid, ids, torch.full_like(ids, dummy))  # (n, L)
        self.geo = geo.index_select(1, self.ids.reshape(-1)).view(N_GEO, *self.ids.shape)
        t = bins.tile
        tile_x = (tiles % bins.tiles_x) * t
        tile_y = torch.div(tiles, bins.tiles_x, rounding_mode="floor") * t
        cx, cy = self.geo[GEO_ROWS.index("cx")], self.geo[GEO_ROWS.index("cy")]
        self.x0c = tile_x.to(geo.dtype)[:, None] - cx  # (n, L)
        self.y0c = tile_y.to(geo.dtype)[:, None] - cy


def _ndc(z: Tensor, near: float, far: float) -> Tensor:
    scale = far / (far - near)
    return scale - (scale * near) / z


@dataclass
class CompositeResult:
    """Per non-empty tile pixel (K,P,...) sums; see :func:`composite_forward`."""

    values: Tensor  # (K,P,C) sum w * vals
    alpha: Tensor  # (K,P) sum w
    depth_sum: Tensor  # (K,P) sum w z
    ndc_mean: Tensor  # (K,P) alpha-weighted mean of m
    ndc_m2: Tensor  # (K,P) sum w (m - mean)^2
    median: Tensor  # (K,P) median depth
    median_pos: Tensor  # (K,P) int64 list position of the median pair, -1 if none
    t_final: Tensor  # (K,P)
    n_pairs: int


def composite_forward(
    geo: Tensor, vals: Tensor, bins: TileBins, near: float, far: float, block: int,
    pairs_per_block: int,
) -> tuple[CompositeResult, Schedule]:
    """Composite every non-empty tile. ``geo`` (N_GEO, M+1) and ``vals`` (M+1, C) include the
    dummy surfel as their last column/row."""
    dtype, device = geo.dtype, geo.device
    p = bins.tile * bins.tile
    tiles = torch.nonzero(bins.counts > 0).squeeze(1)
    # Longest lists first: a chunk then holds tiles of similar length, so padding stays small.
    tiles = tiles[torch.sort(bins.counts[tiles], descending=True, stable=True).indices]
    k = tiles.shape[0]
    n_vals = vals.shape[1]
    zeros = lambda *shape: torch.zeros(*shape, dtype=dtype, device=device)  # noqa: E731
    res = CompositeResult(
        values=zeros(k, p, n_vals), alpha=zeros(k, p), depth_sum=zeros(k, p), ndc_mean=zeros(k, p),
        ndc_m2=zeros(k, p), median=zeros(k, p),
        median_pos=torch.full((k, p), -1, dtype=torch.int64, device=device),
        t_final=torch.ones(k, p, dtype=dtype, device=device), n_pairs=0,
    )
    t_run = torch.ones(k, p, dtype=dtype, device=device)
    schedule = Schedule(tiles=tiles, blocks=[])
    dummy = geo.shape[1] - 1
    chunk = max(1, pairs_per_block // (block * p))
    counts_sorted = bins.counts[tiles]
    for c0 in range(0, k, chunk):
        active = torch.arange(c0, min(k, c0 + chunk), device=device)
        start = 0
        while active.numel() > 0:
            t_start = t_run[active]
            blk = _Block(bins, tiles[active], start, block, geo, dummy)
            pairs = _Pairs(blk.geo, blk.x0c, blk.y0c, bins.tile, near, keep_all=False)
            res.n_pairs += pairs.alpha.numel()
            _accumulate(res, active, start, t_start, t_run, pairs, vals[blk.ids], near, far)
            schedule.blocks.append((active, start, t_start))
            start += block
            alive = (counts_sorted[active] > start) & (t_run[active] > 0).any(1)
            active = active[alive]
    return res, schedule


def _accumulate(res: CompositeResult, active: Tensor, start: int, t_start: Tensor, t_run: Tensor,
                pairs: _Pairs, vals_e: Tensor, near: float, far: float) -> None:
    alpha, z = pairs.alpha, pairs.z
    f = 1.0 - alpha
    t_incl = torch.cumprod(f, 1).mul_(t_start[:, None, :])
    t_excl = torch.cat([t_start[:, None, :], t_incl[:, :-1]], 1)
    keep = t_incl >= T_STOP
    w = alpha * t_excl * keep
    res.values[active] += torch.bmm(w.transpose(1, 2), vals_e)
    blk_a = w.sum(1)
    zk = z.clamp_min(near)
    res.depth_sum[active] += (w * zk).sum(1)
    m = _ndc(zk, near, far)
    blk_mean = (w * m).sum(1) / blk_a.clamp_min(torch.finfo(w.dtype).tiny)
    blk_m2 = (w * (m - blk_mean[:, None]).square_()).sum(1)
    # Chan et al.'s merge of weighted means and squared deviations (stable for close depths).
    acc_a = res.alpha[active]
    new_a = acc_a + blk_a
    delta = blk_mean - res.ndc_mean[active]
    share = blk_a / new_a.clamp_min(torch.finfo(w.dtype).tiny)
    res.ndc_mean[active] += delta * share
    res.ndc_m2[active] += blk_m2 + delta * delta * acc_a * share
    res.alpha[active] = new_a
    # Median: the last contributing pair whose incoming T is > MEDIAN_T.
    marks = (t_excl > MEDIAN_T) & (alpha > 0)
    iota = torch.arange(1, alpha.shape[1] + 1, device=alpha.device)[None, :, None]
    last = (marks * iota).amax(1)  # (n,P), 0 if none
    found = last > 0
    z_med = torch.gather(z, 1, (last - 1).clamp_min(0)[:, None, :]).squeeze(1)
    res.median[active] = torch.where(found, z_med, res.median[active])
    res.median_pos[active] = torch.where(found, last - 1 + start, res.median_pos[active])
    # Transmittance after the kept pairs, and the stop.
    live = t_start > 0
    t_end = torch.minimum(t_start, 2.0 - (keep * (2.0 - t_incl)).amax(1))
    stopped = t_incl[:, -1] < T_STOP
    res.t_final[active] = torch.where(live, t_end, res.t_final[active])
    t_run[active] = torch.where(live & ~stopped, t_end, torch.zeros_like(t_end))


def composite_backward(
    geo: Tensor, vals: Tensor, bins: TileBins, schedule: Schedule, res: CompositeResult,
    grads: dict[str, Tensor], background_grad_coef: Optional[Tensor], near: float, far: float,
    block: int,
) -> tuple[Tensor, Tensor]:
    """Gradients w.r.t. ``geo`` (N_GEO, M+1) and ``vals`` (M+1, C).

    ``grads`` holds per tile pixel (K,P,...) upstream gradients: values (C), alpha, depth,
    median, distortion. ``background_grad_coef`` (K,P): g_F . background, or None.
    """
    dtype, device = geo.dtype, geo.device
    t = bins.tile
    p = t * t
    dummy = geo.shape[1] - 1
    tiny = torch.finfo(dtype).tiny
    has_alpha = res.alpha > 0
    inv_a = torch.where(has_alpha, 1.0 / res.alpha.clamp_min(tiny), torch.zeros_like(res.alpha))
    depth = res.depth_sum * inv_a
    g_vals, g_alpha, g_depth = grads["values"], grads["alpha"], grads["depth"]
    g_median, g_dist = grads["median"], grads["distortion"]
    g_z_lin = g_depth * inv_a  # coefficient of z_k in dL/dw_k
    g_const = g_alpha - g_depth * depth * inv_a + g_dist * res.ndc_m2
    g_sq = g_dist * res.alpha  # coefficient of (m_k - mean)^2
    g_dm = 2.0 * g_dist * res.alpha  # dL/dm_k = w_k * g_dm * (m_k - mean)
    carry = res.t_final * background_grad_coef if background_grad_coef is not None else torch.zeros_like(res.alpha)
    carry = carry.clone()

    grad_geo = torch.zeros(N_GEO, dummy + 1, dtype=dtype, device=device)
    grad_vals_t = torch.zeros(vals.shape[1], dummy + 1, dtype=dtype, device=device)
    offs = torch.arange(t, dtype=dtype, device=device)
    pix = torch.stack([offs.repeat(t), offs.repeat_interleave(t), torch.ones(p, dtype=dtype, device=device)], 1)
    scale = far / (far - near)
    row = {name: i for i, name in enumerate(GEO_ROWS)}

    for active, start, t_start in reversed(schedule.blocks):
        tiles = schedule.tiles[active]
        blk = _Block(bins, tiles, start, block, geo, dummy)
        pr = _Pairs(blk.geo, blk.x0c, blk.y0c, t, near, keep_all=True)
        alpha, z = pr.alpha, pr.z
        f = 1.0 - alpha
        t_incl = torch.cumprod(f, 1).mul_(t_start[:, None, :])
        t_excl = torch.cat([t_start[:, None, :], t_incl[:, :-1]], 1)
        keep = (t_incl >= T_STOP) & pr.contrib
        w = alpha * t_excl * keep
        zk = z.clamp_min(near)
        m_dev = _ndc(zk, near, far) - res.ndc_mean[active][:, None, :]
        vals_e = vals[blk.ids]  # (n, L, C)
        gfn = g_vals[active]  # (n, P, C)
        g = torch.bmm(vals_e, gfn.transpose(1, 2))  # dL/dw_k, (n, L, P)
        g += g_const[active][:, None, :]
        g.addcmul_(zk, g_z_lin[active][:, None, :])
        g.addcmul_(m_dev * m_dev, g_sq[active][:, None, :])
        wg = w * g
        incl = torch.cumsum(wg, 1)
        block_sum = incl[:, -1]
        suffix = (carry[active] + block_sum)[:, None, :] - incl
        carry[active] += block_sum
        d_alpha = (t_excl * g - suffix / f) * keep
        # Direct depth terms: expected depth, distortion through m, median.
        dz = w * (g_z_lin[active][:, None, :]
                  + g_dm[active][:, None, :] * m_dev * (scale * near) / (zk * zk))
        pos = torch.arange(start, start + alpha.shape[1], device=device)[None, :, None]
        dz += (pos == res.median_pos[active][:, None, :]) * g_median[active][:, None, :]
        # alpha = min(0.99, o G), G = exp(-rho / 2).
        d_alpha = d_alpha * (pr.o_gauss < ALPHA_MAX)
        d_rho = -0.5 * pr.o_gauss * d_alpha
        d_rho3 = d_rho * pr.use3
        dz3 = dz * pr.use3
        stack = torch.empty(7, *alpha.shape, dtype=dtype, device=device)
        coef = 2.0 * d_rho3 * pr.rq
        torch.mul(coef, pr.u, out=stack[0])
        torch.mul(coef, pr.v, out=stack[1])
        torch.mul(-(2.0 * d_rho3 * pr.rho3 + dz3 * pr.z3), pr.rq, out=stack[2])
        torch.sub(d_rho, d_rho3, out=stack[3])
        torch.mul(dz3, pr.rq, out=stack[4])
        torch.mul(pr.gauss, d_alpha, out=stack[5])
        torch.sub(dz, dz3, out=stack[6])
        sums = (stack.view(7, -1, p) @ pix).view(7, *blk.ids.shape, 3)
        s1 = sums[..., 2]
        sx = sums[..., 0] + blk.x0c * s1
        sy = sums[..., 1] + blk.y0c * s1
        ge = blk.geo
        d_geo = torch.stack([
            sx[0], sy[0], sx[1], sy[1], sx[2], sy[2],
            s1[2], s1[4],
            -(ge[row["A00"]] * s1[0] + ge[row["A10"]] * s1[1] + ge[row["A20"]] * s1[2]) - 4.0 * sx[3],
            -(ge[row["A01"]] * s1[0] + ge[row["A11"]] * s1[1] + ge[row["A21"]] * s1[2]) - 4.0 * sy[3],
            s1[6], s1[5],
        ])
        ids = blk.ids.reshape(-1)
        grad_geo.index_add_(1, ids, d_geo.view(N_GEO, -1))
        d_vals = torch.bmm(w, gfn)  # (n, L, C)
        grad_vals_t.index_add_(1, ids, d_vals.view(-1, vals.shape[1]).T)
    return grad_geo, grad_vals_t.T
