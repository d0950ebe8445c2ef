"""Front-to-back compositing of binned surfels in vectorised torch, with a recomputing backward.

Work is laid out as blocks of shape (n, L, P): n tiles of P = t*t pixels against the next L
entries of each tile's list (padded with a dummy surfel of opacity 0). Blocks advance through
the lists front to back with the per-pixel state (transmittance, running sums) carried between
them; a tile leaves once its list ends or all its pixels have stopped. Tiles go in chunks of at
most ``pairs_per_block`` pairs per block: that bounds the working memory, and keeping it small
keeps every temporary in cache (on a 2-core machine this, not arithmetic, sets the speed).

How the transmittance stop is reproduced without a per-pixel loop: with f_k = 1 - alpha_k for a
contributing pair and 1 otherwise, T_incl = T_start * cumprod(f) is non-increasing along the
list (exactly so in floating point too), so "no pair with T (1 - alpha) < 1e-4 so far, this one
included" is T_incl >= 1e-4, which holds on a prefix of the list. Pairs past it get weight 0;
a pixel whose prefix ends inside a block is stopped (its running T becomes 0, later blocks keep
nothing). The median pair is likewise found from a prefix count: T drops only at contributing
pairs, so the last contributing pair with incoming T > 0.5 is the pair where T_incl first falls
to <= 0.5, or, if T never does, the last contributing pair of the list.

The per-surfel parameters (``geo`` columns, :data:`GEO_COLUMNS`) are the homogeneous-plane
intersection written about the projected centre c: with (x', y') = (x, y) - c,
    q_x = A00 x' + A01 y',  q_y = A10 x' + A11 y',  q_z = qzc + A20 x' + A21 y',
where A's columns are T_v x T_w and T_w x T_u and qzc = det(M) / z_c (q at the centre is
(0, 0, det/z_c)); u = q_x/q_z, v = q_y/q_z and the intersection depth is det(M)/q_z. This is
algebraically the 2DGS definition; centring removes the cancellation of large pixel coordinates,
and the columns are scaled per surfel (ratios are unchanged) so nothing overflows. Grazing
pairs need no branch: rho_3d is clamped at 1e4 (with 1/q_z bounded), and a pair with
rho_3d >= 1e4 either takes rho_2d or has alpha = 0, exactly as with rho_3d = inf.

The backward recomputes each block (nothing per pair is stored) and walks the blocks back to
front, carrying per pixel the suffix sum S_k = sum_{j>k} w_j g_j + T_final b, g_j = dL/dw_j;
then dL/dalpha_k = T_k g_k - S_k / (1 - alpha_k) (the 2DGS recursion).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from moomins.rasterizers.base import ALPHA_MAX, ALPHA_MIN, MEDIAN_T, PARALLEL_RATIO, T_STOP
from moomins.rasterizers.torch_binning import TileBins

GEO_COLUMNS = ("A00", "A01", "A10", "A11", "A20", "A21", "qzc", "det", "cx", "cy", "zc", "opacity")
N_GEO = len(GEO_COLUMNS)
_RQ_CLAMP = 1e30  # bound on |1/q_z| (q is scaled to at most 1 per surfel): no inf, no NaN


def dummy_geo_row(dtype: torch.dtype, device: torch.device) -> Tensor:
    """(1, N_GEO) parameters of the padding surfel: opacity 0, so it never contributes."""
    row = torch.zeros(1, N_GEO, dtype=dtype, device=device)
    row[0, GEO_COLUMNS.index("qzc")] = 1.0
    row[0, GEO_COLUMNS.index("zc")] = 1.0
    return row


@dataclass
class Schedule:
    """The blocks the forward pass evaluated, replayed in reverse by the backward pass.

    tiles (K,) int64: the non-empty tile ids; per-pixel results are indexed by position in it.
    blocks: per block (positions (n,) into ``tiles``, list start, T at block start (n,P)).
    """

    tiles: Tensor
    blocks: list[tuple[Tensor, int, Tensor]]


@dataclass
class CompositeResult:
    """Per non-empty tile pixel (K,P,...) results of :func:`composite_forward`."""

    values: Tensor  # (K,P,C) sum w * vals
    alpha: Tensor  # sum w
    depth_sum: Tensor  # sum w z
    ndc_mean: Tensor  # alpha-weighted mean of the NDC depth m
    ndc_m2: Tensor  # sum w (m - mean)^2  (distortion = alpha * ndc_m2)
    median: Tensor  # median depth (0 where nothing contributes)
    median_pos: Tensor  # int64 list position of the median pair, -1 if none
    t_final: Tensor
    n_pairs: int


_STATE = ("values", "alpha", "depth_sum", "ndc_mean", "ndc_m2", "median", "median_pos", "t_final")


class _Workspace:
    """Reusable (n, L, P) buffers: fresh large allocations are what is slow here."""

    def __init__(self, size: int, dtype: torch.dtype, device: torch.device) -> None:
        self.size, self.dtype, self.device = size, dtype, device
        self._buffers: dict[str, Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...]) -> Tensor:
        numel = 1
        for s in shape:
            numel *= s
        buf = self._buffers.get(name)
        if buf is None or buf.numel() < numel:
            buf = torch.empty(max(numel, self.size), dtype=self.dtype, device=self.device)
            self._buffers[name] = buf
        return buf[:numel].view(shape)


class _Entries:
    """One block's entries: surfel ids (n,L), their parameters and tile-relative offsets."""

    def __init__(self, bins: TileBins, tiles: Tensor, start: int, length: int, geo: Tensor) -> None:
        dummy = geo.shape[0] - 1
        pos = torch.arange(start, start + length, device=tiles.device)
        valid = pos[None, :] < bins.counts.index_select(0, tiles)[:, None]
        entry = bins.offsets.index_select(0, tiles)[:, None] + pos[None, :]
        entry = torch.where(valid, entry, torch.zeros_like(entry))
        ids = (bins.surfel_ids.index_select(0, entry.view(-1)).view(entry.shape) if bins.n_entries
               else torch.zeros_like(entry))
        self.ids = torch.where(valid, ids, torch.full_like(ids, dummy))
        n = tiles.shape[0]
        self.geo = geo.index_select(0, self.ids.view(-1)).view(n, length, N_GEO)
        self.col = {name: self.geo[..., i] for i, name in enumerate(GEO_COLUMNS)}
        t = bins.tile
        tile_x = (tiles % bins.tiles_x) * t
        tile_y = torch.div(tiles, bins.tiles_x, rounding_mode="floor") * t
        self.x0c = tile_x.to(geo.dtype)[:, None] - self.col["cx"]  # (n, L): x - c_x at dx = 0
        self.y0c = tile_y.to(geo.dtype)[:, None] - self.col["cy"]


class _Pixels:
    """Pixel offsets of a t x t tile, p = dy * t + dx, and the basis of the affine planes."""

    def __init__(self, tile: int, dtype: torch.dtype, device: torch.device) -> None:
        offs = torch.arange(tile, dtype=dtype, device=device)
        self.dx = offs.repeat(tile)
        self.dy = offs.repeat_interleave(tile)
        ones = torch.ones_like(self.dx)
        self.basis = torch.stack([self.dx, self.dy, ones], 1)  # (P,3), for the backward's sums
        # Planes: value(p) = c0 + c1 dx + c2 dy + c3 * 2 (dx^2 + dy^2).
        self.planes = torch.stack([ones, self.dx, self.dy, 2.0 * (self.dx ** 2 + self.dy ** 2)])


def _threshold_below(value: float, dtype: torch.dtype) -> float:
    """The largest number of ``dtype`` below ``value``: x > it  <=>  x >= value (for F.threshold)."""
    v = torch.tensor(value, dtype=dtype)
    return float(torch.nextafter(v, torch.zeros_like(v)))


# exp(-RHO_EXP_MAX / 2) * 1 < 1/255 by far, and stays a normal float32: clamping rho there keeps
# every alpha exact (such pairs are below 1/255 either way) and avoids denormals, which are
# ~100x slower on x86. Transmittance past the stop is floored likewise (it is never used).
_RHO_EXP_MAX = 150.0
_T_FLOOR = 1e-30


def _evaluate(ws: _Workspace, ent: _Entries, pix: _Pixels, near: float, t_start: Tensor,
              alpha_min_below: float) -> dict[str, Tensor]:
    """Alpha, depth, transmittance and weights of every pair of a block (all (n,L,P))."""
    c = ent.col
    n, length = ent.ids.shape
    p = pix.dx.shape[0]
    shape = (n, length, p)
    x0c, y0c = ent.x0c, ent.y0c
    # The four affine planes q_x, q_y, q_z, rho_2d in one matmul: per entry the coefficients of
    # (1, dx, dy, 2(dx^2 + dy^2)); a broadcast per-entry multiply-add costs several times more.
    zero = torch.zeros_like(x0c)
    coef = torch.stack([
        torch.stack([c["A00"] * x0c + c["A01"] * y0c, c["A00"], c["A01"], zero], -1),
        torch.stack([c["A10"] * x0c + c["A11"] * y0c, c["A10"], c["A11"], zero], -1),
        torch.stack([c["qzc"] + c["A20"] * x0c + c["A21"] * y0c, c["A20"], c["A21"], zero], -1),
        torch.stack([2.0 * (x0c * x0c + y0c * y0c), 4.0 * x0c, 4.0 * y0c, torch.ones_like(x0c)], -1),
    ]).view(4, n * length, 4)
    planes = torch.matmul(coef, pix.planes, out=ws.get("planes", (4, n * length, p))).view(4, *shape)
    u, v, rq, rho = planes.unbind(0)
    rq.reciprocal_().clamp_(-_RQ_CLAMP, _RQ_CLAMP)
    u.mul_(rq)
    v.mul_(rq)
    rho3 = torch.mul(u, u, out=ws.get("rho3", shape)).addcmul_(v, v).clamp_max_(PARALLEL_RATIO)
    use3 = torch.le(rho3, rho, out=ws.get("use3", shape))
    gauss = torch.minimum(rho3, rho, out=rho).clamp_max_(_RHO_EXP_MAX).mul_(-0.5).exp_()
    alpha = torch.mul(gauss, c["opacity"][..., None], out=ws.get("alpha", shape)).clamp_max_(ALPHA_MAX)
    zc = c["zc"][..., None]
    z = torch.mul(rq, c["det"][..., None], out=ws.get("z", shape)).sub_(zc).mul_(use3).add_(zc)
    alpha.mul_(torch.ge(z, near, out=ws.get("tmp", shape)))
    F.threshold(alpha, alpha_min_below, 0.0, inplace=True)  # alpha >= 1/255, else 0
    z.clamp_min_(near)  # changes only pairs that do not contribute; keeps 1/z finite
    f = torch.neg(alpha, out=ws.get("f", shape)).add_(1.0)
    t_incl = torch.cumprod(f, 1, out=ws.get("t_incl", shape)).mul_(t_start[:, None, :])
    keep = torch.ge(t_incl, T_STOP, out=ws.get("keep", shape))
    t_incl.clamp_min_(_T_FLOOR)  # only pairs past the stop change (they are not kept)
    w = torch.div(alpha, f, out=ws.get("w", shape)).mul_(t_incl).mul_(keep)  # alpha * T_excl * keep
    return {"u": u, "v": v, "rq": rq, "rho3": rho3, "use3": use3, "gauss": gauss, "alpha": alpha,
            "z": z, "f": f, "t_incl": t_incl, "keep": keep, "w": w}


def _last_nonzero(mask: Tensor, iota: Tensor) -> Tensor:
    """(n,P) index+1 of the last nonzero of ``mask`` (n,L,P) along L, 0 if none (in place)."""
    x = mask.mul_(iota)
    while x.shape[1] > 1:
        half = x.shape[1] // 2
        head = torch.maximum(x[:, :half], x[:, half:2 * half])
        if x.shape[1] % 2:
            head[:, :1] = torch.maximum(head[:, :1], x[:, -1:])
        x = head
    return x[:, 0]


def composite_forward(geo: Tensor, vals: Tensor, bins: TileBins, near: float, far: float,
                      block: int, pairs_per_block: int) -> tuple[CompositeResult, Schedule]:
    """Composite every non-empty tile. ``geo`` (M+1, N_GEO) and ``vals`` (M+1, C) end with the
    dummy surfel's row."""
    dtype, device = geo.dtype, geo.device
    p = bins.tile * bins.tile
    tiles = torch.nonzero(bins.counts > 0).squeeze(1)
    # Longest lists first: a chunk then holds tiles of similar length, so padding stays small.
    tiles = tiles[torch.sort(bins.counts[tiles], descending=True, stable=True).indices]
    k, n_vals = tiles.shape[0], vals.shape[1]
    res = CompositeResult(
        values=torch.zeros(k, p, n_vals, dtype=dtype, device=device),
        alpha=torch.zeros(k, p, dtype=dtype, device=device),
        depth_sum=torch.zeros(k, p, dtype=dtype, device=device),
        ndc_mean=torch.zeros(k, p, dtype=dtype, device=device),
        ndc_m2=torch.zeros(k, p, dtype=dtype, device=device),
        median=torch.zeros(k, p, dtype=dtype, device=device),
        median_pos=torch.full((k, p), -1, dtype=torch.int64, device=device),
        t_final=torch.ones(k, p, dtype=dtype, device=device), n_pairs=0,
    )
    schedule = Schedule(tiles=tiles, blocks=[])
    chunk = max(1, pairs_per_block // (block * p))
    ws = _Workspace(min(chunk, max(k, 1)) * block * p, dtype, device)
    pix = _Pixels(bins.tile, dtype, device)
    counts = bins.counts[tiles]
    iota = torch.arange(1, block + 1, dtype=dtype, device=device)[None, :, None]
    a_below = _threshold_below(ALPHA_MIN, dtype)
    scale = far / (far - near)
    tiny = torch.finfo(dtype).tiny
    for c0 in range(0, k, chunk):
        pos = torch.arange(c0, min(k, c0 + chunk), device=device)
        st = {name: getattr(res, name).index_select(0, pos) for name in _STATE}
        t_run = torch.ones(pos.shape[0], p, dtype=dtype, device=device)
        start = 0
        while pos.numel() > 0:
            ent = _Entries(bins, tiles[pos], start, block, geo)
            t_start = t_run
            pr = _evaluate(ws, ent, pix, near, t_start, a_below)
            res.n_pairs += pr["w"].numel()
            schedule.blocks.append((pos, start, t_start))
            t_run = _accumulate(st, pr, vals.index_select(0, ent.ids.view(-1)).view(*ent.ids.shape, -1),
                                t_start, start, ws, iota, near, scale, tiny)
            start += block
            alive = (counts.index_select(0, pos) > start) & (t_run > 0).any(1)
            if not bool(alive.all()):
                done = torch.nonzero(~alive).squeeze(1)
                for name in _STATE:
                    getattr(res, name).index_copy_(0, pos[done], st[name][done])
                keep = torch.nonzero(alive).squeeze(1)
                st = {name: value[keep] for name, value in st.items()}
                pos, t_run = pos[keep], t_run[keep]
    return res, schedule


def _accumulate(st: dict[str, Tensor], pr: dict[str, Tensor], vals_e: Tensor, t_start: Tensor,
                start: int, ws: _Workspace, iota: Tensor, near: float, scale: float,
                tiny: float) -> Tensor:
    """Add one block to the per-pixel state ``st`` (in place); returns T for the next block."""
    w, z, alpha, t_incl = pr["w"], pr["z"], pr["alpha"], pr["t_incl"]
    shape, length = w.shape, w.shape[1]
    tmp = ws.get("tmp", shape)
    st["values"] += torch.bmm(w.transpose(1, 2), vals_e)
    blk_a = w.sum(1)
    st["depth_sum"] += torch.mul(w, z, out=tmp).sum(1)
    m = torch.reciprocal(z, out=ws.get("m", shape)).mul_(-scale * near).add_(scale)
    blk_mean = torch.mul(w, m, out=tmp).sum(1).div_(blk_a.clamp_min(tiny))
    blk_m2 = m.sub_(blk_mean[:, None, :]).square_().mul_(w).sum(1)
    # Chan et al.'s merge of weighted means and squared deviations: stable for close depths.
    acc_a = st["alpha"]
    new_a = acc_a + blk_a
    delta = blk_mean - st["ndc_mean"]
    share = blk_a / new_a.clamp_min(tiny)
    st["ndc_mean"] += delta * share
    st["ndc_m2"] += blk_m2 + delta * delta * acc_a * share
    st["alpha"] = new_a
    # Median (see the module docstring): the crossing pair, else the last contributing pair.
    above = torch.gt(t_incl, MEDIAN_T, out=tmp).sum(1)  # prefix length with T_incl > 0.5
    crossing = (t_start > MEDIAN_T) & (above < length)
    last = _last_nonzero(torch.gt(alpha, 0.0, out=tmp), iota) - 1  # -1: none in this block
    idx = torch.where(crossing, above, last).to(torch.int64)
    found = (crossing | ((t_start > MEDIAN_T) & (last >= 0)))
    z_med = torch.gather(z, 1, idx.clamp_min(0)[:, None, :]).squeeze(1)
    st["median"] = torch.where(found, z_med, st["median"])
    st["median_pos"] = torch.where(found, idx + start, st["median_pos"])
    # Transmittance after the kept prefix, and the stop.
    n_keep = pr["keep"].sum(1).to(torch.int64)
    t_kept = torch.gather(t_incl, 1, (n_keep - 1).clamp_min(0)[:, None, :]).squeeze(1)
    t_end = torch.where(n_keep > 0, t_kept, t_start)
    live = t_start > 0
    st["t_final"] = torch.where(live, t_end, st["t_final"])
    return torch.where(live & (n_keep == length), t_end, torch.zeros_like(t_end))


def composite_backward(geo: Tensor, vals: Tensor, bins: TileBins, schedule: Schedule,
                       res: CompositeResult, grads: dict[str, Tensor],
                       background_coef: Optional[Tensor], near: float, far: float,
                       block: int) -> tuple[Tensor, Tensor]:
    """Gradients w.r.t. ``geo`` (M+1, N_GEO) and ``vals`` (M+1, C).

    ``grads`` holds per tile pixel (K,P,...) upstream gradients: values (C), alpha, depth,
    median, distortion. ``background_coef`` (K,P): g_features . background, or None.
    """
    dtype, device = geo.dtype, geo.device
    tiny = torch.finfo(dtype).tiny
    has = res.alpha > 0
    inv_a = torch.where(has, 1.0 / res.alpha.clamp_min(tiny), torch.zeros_like(res.alpha))
    depth = res.depth_sum * inv_a
    scale = far / (far - near)
    g_dist = grads["distortion"]
    # dL/dw_k = gF.f_k + gN.n_k + g_const + g_zlin z_k + g_sq (m_k - mean)^2   (see torch_backend)
    per_pixel = {
        "g_vals": grads["values"],
        "g_const": grads["alpha"] - grads["depth"] * depth * inv_a + g_dist * res.ndc_m2,
        "g_zlin": grads["depth"] * inv_a,
        "g_sq": g_dist * res.alpha,
        "g_dm": (2.0 * scale * near) * g_dist * res.alpha,  # dL/dz via m: w g_dm (m - mean) / z^2
        "g_median": grads["median"],
        "mean": res.ndc_mean,
        "median_pos": res.median_pos,
    }
    carry = (res.t_final * background_coef if background_coef is not None
             else torch.zeros_like(res.alpha))
    grad_geo_t = torch.zeros(N_GEO, geo.shape[0], dtype=dtype, device=device)
    grad_vals_t = torch.zeros(vals.shape[1], vals.shape[0], dtype=dtype, device=device)
    pix = _Pixels(bins.tile, dtype, device)
    p = pix.dx.shape[0]
    largest = max((b[0].shape[0] for b in schedule.blocks), default=1)
    ws = _Workspace(largest * block * p, dtype, device)
    a_below = _threshold_below(ALPHA_MIN, dtype)
    any_median = bool((grads["median"] != 0).any())

    for pos, start, t_start in reversed(schedule.blocks):
        ent = _Entries(bins, schedule.tiles[pos], start, block, geo)
        pr = _evaluate(ws, ent, pix, near, t_start, a_below)
        px = {name: value.index_select(0, pos) for name, value in per_pixel.items()}
        shape = pr["w"].shape
        w, z, alpha, f, rq, use3 = pr["w"], pr["z"], pr["alpha"], pr["f"], pr["rq"], pr["use3"]
        vals_e = vals.index_select(0, ent.ids.view(-1)).view(*ent.ids.shape, -1)
        gfn = px["g_vals"]
        g = torch.bmm(vals_e, gfn.transpose(1, 2), out=ws.get("g", shape))
        g.add_(px["g_const"][:, None, :]).addcmul_(z, px["g_zlin"][:, None, :])
        m_dev = torch.reciprocal(z, out=ws.get("m", shape)).mul_(-scale * near).add_(scale)
        m_dev.sub_(px["mean"][:, None, :])
        tmp = torch.mul(m_dev, m_dev, out=ws.get("tmp", shape))
        g.addcmul_(tmp, px["g_sq"][:, None, :])
        # Suffix sums S_k, back to front through the blocks.
        suffix = torch.cumsum(torch.mul(w, g, out=tmp), 1, out=ws.get("suffix", shape))
        carry_blk = carry.index_select(0, pos)
        total = carry_blk + suffix[:, -1]
        carry.index_copy_(0, pos, total)
        suffix.neg_().add_(total[:, None, :])
        # dL/dalpha for kept, contributing, unclamped pairs (alpha = o G there).
        mask = torch.gt(w, 0.0, out=ws.get("keep", shape)).mul_(torch.lt(alpha, ALPHA_MAX, out=tmp))
        d_alpha = g.mul_(pr["t_incl"]).sub_(suffix).div_(f).mul_(mask)  # (T_excl g - S) / ... see below
        # Direct depth terms: expected depth, distortion through m, median.
        dz = m_dev.mul_(px["g_dm"][:, None, :]).div_(z).div_(z).add_(px["g_zlin"][:, None, :]).mul_(w)
        if any_median:
            rel = px["median_pos"] - start
            hit = (rel >= 0) & (rel < shape[1]) & (px["g_median"] != 0)
            if bool(hit.any()):
                iota = torch.arange(shape[1], device=device)[None, :, None]
                onehot = torch.eq(iota, rel[:, None, :], out=tmp)
                dz.addcmul_(onehot, (px["g_median"] * hit)[:, None, :])
        stack = ws.get("stack", (7,) + tuple(shape))
        d_rho = torch.mul(alpha, d_alpha, out=ws.get("u_grad", shape)).mul_(-0.5)
        d_rho3 = torch.mul(d_rho, use3, out=stack[3])
        dz3 = torch.mul(dz, use3, out=ws.get("dz3", shape))
        coef = torch.mul(d_rho3, rq, out=tmp).mul_(2.0)
        torch.mul(coef, pr["u"], out=stack[0])
        torch.mul(coef, pr["v"], out=stack[1])
        torch.mul(d_rho3, pr["rho3"], out=stack[2]).mul_(2.0).addcmul_(dz3, z).mul_(rq).neg_()
        torch.sub(d_rho, d_rho3, out=stack[3])  # rho_2d part (overwrites d_rho3, no longer needed)
        torch.mul(dz3, rq, out=stack[4])
        torch.mul(pr["gauss"], d_alpha, out=stack[5])
        torch.sub(dz, dz3, out=stack[6])
        sums = (stack.view(7, -1, p) @ pix.basis).view(7, *ent.ids.shape, 3)
        s1 = sums[..., 2]
        sx = sums[..., 0] + ent.x0c * s1
        sy = sums[..., 1] + ent.y0c * s1
        ge = ent.col
        d_geo = torch.stack([
            sx[0], sy[0], sx[1], sy[1], sx[2], sy[2], s1[2], s1[4],
            -(ge["A00"] * s1[0] + ge["A10"] * s1[1] + ge["A20"] * s1[2]) - 4.0 * sx[3],
            -(ge["A01"] * s1[0] + ge["A11"] * s1[1] + ge["A21"] * s1[2]) - 4.0 * sy[3],
            s1[6], s1[5],
        ])
        # index_add_ along dim 1 of a (K, M) table is several times faster than along dim 0.
        ids = ent.ids.view(-1)
        grad_geo_t.index_add_(1, ids, d_geo.view(N_GEO, -1))
        d_vals = torch.bmm(w, gfn).view(-1, vals.shape[1])
        grad_vals_t.index_add_(1, ids, d_vals.T)
    return grad_geo_t.T, grad_vals_t.T
