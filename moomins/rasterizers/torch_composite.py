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
nothing). The median pair is likewise found from a count: T drops only at contributing pairs,
so the last contributing pair with incoming T > 0.5 is the pair where T_incl first falls to
<= 0.5, or, if T never does, the last contributing pair of the list.

The pairs themselves are evaluated by ``torch_pairs.evaluate``.

The backward recomputes each block (nothing per pair is stored) and walks the blocks back to
front, carrying per pixel the suffix sum S_k = sum_{j>k} w_j g_j + T_final b, g_j = dL/dw_j;
then dL/dalpha_k = T_k g_k - S_k / (1 - alpha_k) (the 2DGS recursion).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from moomins.rasterizers.base import ALPHA_MAX, ALPHA_MIN, MEDIAN_T, PARALLEL_RATIO
from moomins.rasterizers.torch_binning import TileBins
from moomins.rasterizers.torch_pairs import (
    N_GEO,
    RQ_CLAMP,
    Entries,
    Pixels,
    Workspace,
    evaluate,
    threshold_below,
)
from moomins.rasterizers.torch_parallel import ChunkWorkers

Block = tuple[Tensor, int, Tensor]  # positions (n,) into Schedule.tiles, list start, T at start (n,P)


@dataclass
class Schedule:
    """The blocks the forward pass evaluated, replayed in reverse by the backward pass.

    tiles (K,) int64: the non-empty tile ids; per-pixel results are indexed by position in it.
    chunks: per chunk of tiles, its blocks in evaluation order (chunks are independent).
    """

    tiles: Tensor
    chunks: list[list[Block]]

    @property
    def blocks(self) -> list[Block]:
        return [b for chunk in self.chunks for b in chunk]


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


def composite_forward(geo: Tensor, vals: Tensor, bins: TileBins, near: float, far: float,
                      block: int, pairs_per_block: int,
                      workers: Optional[ChunkWorkers] = None) -> tuple[CompositeResult, Schedule]:
    """Composite every non-empty tile. ``geo`` (M+1, N_GEO) and ``vals`` (M+1, C) end with the
    dummy surfel's row. Chunks of tiles run on ``workers`` (default: the calling thread)."""
    dtype, device = geo.dtype, geo.device
    p = bins.tile * bins.tile
    tiles = torch.nonzero(bins.counts > 0).squeeze(1)
    # Longest lists first: a chunk then holds tiles of similar length, so padding stays small,
    # and the heavy chunks start first.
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
    chunk = max(1, pairs_per_block // (block * p))
    pool = workers or ChunkWorkers(torch.device("cuda") if geo.is_cuda else torch.device("cpu"), 1)
    ctx = _ForwardContext(geo, vals, bins, tiles, res, near, far, block,
                          min(chunk, max(k, 1)) * block * p, pool)
    chunks = pool.map(ctx.run_chunk, range(0, k, chunk))
    res.n_pairs = sum(n for _, n in chunks)
    return res, Schedule(tiles=tiles, chunks=[blocks for blocks, _ in chunks])


class _ForwardContext:
    """What every forward chunk shares; ``run_chunk`` may run in any worker thread."""

    def __init__(self, geo: Tensor, vals: Tensor, bins: TileBins, tiles: Tensor,
                 res: CompositeResult, near: float, far: float, block: int, ws_size: int,
                 pool: ChunkWorkers) -> None:
        self.geo, self.vals, self.bins, self.tiles, self.res = geo, vals, bins, tiles, res
        self.near, self.block, self.pool, self.ws_size = near, block, pool, ws_size
        self.chunk = max(1, ws_size // (block * bins.tile * bins.tile))
        dtype, device = geo.dtype, geo.device
        self.pix = Pixels(bins.tile, dtype, device)
        self.counts = bins.counts[tiles]
        self.a_below = threshold_below(ALPHA_MIN, dtype)
        self.scale = far / (far - near)
        self.tiny = torch.finfo(dtype).tiny

    def run_chunk(self, c0: int) -> tuple[list[Block], int]:
        res, geo, block = self.res, self.geo, self.block
        dtype, device = geo.dtype, geo.device
        p = self.pix.dx.shape[0]
        ws = self.pool.cached(("forward", dtype, device), lambda: Workspace(self.ws_size, dtype, device))
        pos = torch.arange(c0, min(self.tiles.shape[0], c0 + self.chunk), device=device)
        st = {name: getattr(res, name).index_select(0, pos) for name in _STATE}
        t_run = torch.ones(pos.shape[0], p, dtype=dtype, device=device)
        blocks: list[Block] = []
        n_pairs = 0
        start = 0
        while pos.numel() > 0:
            ent = Entries(self.bins, self.tiles[pos], start, block, geo)
            t_start = t_run
            pr = evaluate(ws, ent, self.pix, self.near, t_start, self.a_below)
            n_pairs += pr["w"].numel()
            blocks.append((pos, start, t_start))
            vals_e = self.vals.index_select(0, ent.ids.view(-1)).view(*ent.ids.shape, -1)
            t_run = _accumulate(st, pr, vals_e, t_start, start, ws, self.near,
                                self.scale, self.tiny)
            start += block
            alive = (self.counts.index_select(0, pos) > start) & (t_run > 0).any(1)
            if not bool(alive.all()):
                done = torch.nonzero(~alive).squeeze(1)
                for name in _STATE:  # chunks own disjoint rows: safe from any thread
                    getattr(res, name).index_copy_(0, pos[done], st[name][done])
                keep = torch.nonzero(alive).squeeze(1)
                st = {name: value[keep] for name, value in st.items()}
                pos, t_run = pos[keep], t_run[keep]
        return blocks, n_pairs


def _accumulate(st: dict[str, Tensor], pr: dict[str, Tensor], vals_e: Tensor, t_start: Tensor,
                start: int, ws: Workspace, near: float, scale: float,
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
    # T_incl falls strictly at each contributing pair (by a factor <= 1 - 1/255) and nowhere
    # else, so that pair's index is the number of entries with T_incl above max(T_last, 0.5).
    t_last = t_incl[:, -1]
    level = torch.clamp_min(t_last, MEDIAN_T)
    idx = torch.gt(t_incl, level[:, None, :], out=tmp).sum(1).to(torch.int64)
    found = (t_start > MEDIAN_T) & (t_last < t_start)
    z_med = torch.gather(z, 1, idx.clamp_max(length - 1)[:, None, :]).squeeze(1)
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
                       block: int, workers: Optional[ChunkWorkers] = None) -> tuple[Tensor, Tensor]:
    """Gradients w.r.t. ``geo`` (M+1, N_GEO) and ``vals`` (M+1, C).

    ``grads`` holds per tile pixel (K,P,...) upstream gradients: values (C), alpha, depth,
    median, distortion. ``background_coef`` (K,P): g_features . background, or None.

    Per pixel, with A = sum w, depth = sum w z / A, mean m_bar and M2 = sum w (m - m_bar)^2
    (distortion = A M2), the loss's derivative w.r.t. a pair's weight is
        g_k = gF.f_k + gN.n_k + g_alpha + g_depth (z_k - depth) / A + g_dist (M2 + A (m_k - m_bar)^2)
    and w.r.t. its depth (directly) w_k (g_depth / A + 2 g_dist A (m_k - m_bar) dm/dz) + the
    median's g where k is the median pair (``_median_backward``).
    """
    dtype, device = geo.dtype, geo.device
    tiny = torch.finfo(dtype).tiny
    has = res.alpha > 0
    inv_a = torch.where(has, 1.0 / res.alpha.clamp_min(tiny), torch.zeros_like(res.alpha))
    depth = res.depth_sum * inv_a
    scale = far / (far - near)
    g_dist = grads["distortion"]
    # g_k = gF.f_k + gN.n_k + g_const + g_zlin z_k + g_sq (m_k - mean)^2 (the docstring's g_k)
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
    pix = Pixels(bins.tile, dtype, device)
    p = pix.dx.shape[0]
    largest = max((b[0].shape[0] for b in schedule.blocks), default=1)
    a_below = threshold_below(ALPHA_MIN, dtype)
    any_median = bool((grads["median"] != 0).any())
    # Terms whose upstream gradient is zero everywhere are skipped (e.g. no distortion loss yet).
    uses_depth = bool((grads["depth"] != 0).any())
    uses_distortion = bool((g_dist != 0).any())
    pool = workers or ChunkWorkers(device, 1)

    n_cols = N_GEO + vals.shape[1]

    def accumulator() -> Tensor:
        # One row per surfel, [d geo | d vals]: a scattered entry then touches one or two cache
        # lines, not one per column (what made index_add_ slow inside the pipeline).
        return torch.zeros(geo.shape[0], n_cols, dtype=dtype, device=device)

    def run_chunk(blocks: list[Block]) -> None:
        ws = pool.cached(("backward", dtype, device), lambda: Workspace(largest * block * p, dtype, device))
        grad = pool.local("grads", accumulator)
        for pos, start, t_start in reversed(blocks):
            _backward_block(pos, start, t_start, ws, grad)

    def _backward_block(pos: Tensor, start: int, t_start: Tensor, ws: Workspace,
                        grad: Tensor) -> None:
        ent = Entries(bins, schedule.tiles[pos], start, block, geo)
        pr = evaluate(ws, ent, pix, near, t_start, a_below)
        px = {name: value.index_select(0, pos) for name, value in per_pixel.items()}
        shape = pr["w"].shape
        w, z, alpha, f, rq, use3 = pr["w"], pr["z"], pr["alpha"], pr["f"], pr["rq"], pr["use3"]
        vals_e = vals.index_select(0, ent.ids.view(-1)).view(*ent.ids.shape, -1)
        gfn = px["g_vals"]
        g = torch.bmm(vals_e, gfn.transpose(1, 2), out=ws.get("g", shape))
        g.add_(px["g_const"][:, None, :])
        if uses_depth:
            g.addcmul_(z, px["g_zlin"][:, None, :])
        tmp = ws.get("tmp", shape)
        if uses_distortion:
            m_dev = torch.reciprocal(z, out=ws.get("m", shape)).mul_(-scale * near).add_(scale)
            m_dev.sub_(px["mean"][:, None, :])
            g.addcmul_(torch.mul(m_dev, m_dev, out=tmp), px["g_sq"][:, None, :])
        # Suffix sums S_k, back to front through the blocks.
        suffix = torch.cumsum(torch.mul(w, g, out=tmp), 1, out=ws.get("suffix", shape))
        carry_blk = carry.index_select(0, pos)
        total = carry_blk + suffix[:, -1]
        carry.index_copy_(0, pos, total)
        suffix.neg_().add_(total[:, None, :])
        # dL/dalpha for kept, contributing, unclamped pairs (alpha = o G there).
        mask = torch.gt(w, 0.0, out=ws.get("keep", shape)).mul_(torch.lt(alpha, ALPHA_MAX, out=tmp))
        # (T_incl g - S) / (1 - alpha) = T_excl g - S / (1 - alpha)
        d_alpha = g.mul_(pr["t_incl"]).sub_(suffix).div_(f).mul_(mask)
        # Direct depth terms: expected depth and distortion through m (the median: see below).
        if uses_distortion:
            dz = m_dev.mul_(px["g_dm"][:, None, :]).div_(z).div_(z).add_(px["g_zlin"][:, None, :]).mul_(w)
        elif uses_depth:
            dz = torch.mul(w, px["g_zlin"][:, None, :], out=ws.get("m", shape))
        else:
            dz = ws.get("m", shape).zero_()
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
        e = ent.ids.numel()
        # Per-entry sums over the tile's pixels of (.), (.) dx, (.) dy: (7, 3, e), rows contiguous.
        # (7, e, P) @ (P, 3), then the small result transposed: the transposed-operand form of
        # this matmul is several times slower.
        sums = torch.matmul(stack.view(7, e, p), pix.basis).transpose(1, 2).contiguous()
        s1 = sums[:, 2]
        x0c, y0c = ent.x0c.reshape(-1), ent.y0c.reshape(-1)
        sx = torch.addcmul(sums[:4, 0], x0c, s1[:4])  # sums of (.) * (x - c_x), planes 0..3
        sy = torch.addcmul(sums[:4, 1], y0c, s1[:4])
        cols = ent.cols.view(N_GEO, e)
        d = ws.get("d_entries", (n_cols, e))  # d loss / d geo columns, then d vals
        d[0:6:2] = sx[:3]
        d[1:6:2] = sy[:3]
        d[6] = s1[2]
        d[7] = s1[4]
        # the centre moves x' = x - c_x in every q plane and in rho_2d = 2 (x'^2 + y'^2)
        torch.mul(cols[0], s1[0], out=d[8]).addcmul_(cols[2], s1[1]).addcmul_(cols[4], s1[2])
        d[8].add_(sx[3], alpha=4.0).neg_()
        torch.mul(cols[1], s1[0], out=d[9]).addcmul_(cols[3], s1[1]).addcmul_(cols[5], s1[2])
        d[9].add_(sy[3], alpha=4.0).neg_()
        d[10] = s1[6]
        d[11] = s1[5]
        d[N_GEO:] = torch.bmm(w, gfn).view(e, -1).T  # d vals: sum_p w gF
        grad.index_add_(0, ent.ids.view(-1), d.T.contiguous())

    pool.map(run_chunk, schedule.chunks)
    parts = pool.all_locals("grads")
    total = parts[0] if parts else accumulator()
    for extra in parts[1:]:
        total += extra
    if any_median:
        _median_backward(geo, bins, schedule, res.median_pos, grads["median"], total)
    return total[:, :N_GEO], total[:, N_GEO:]


def _median_backward(geo: Tensor, bins: TileBins, schedule: Schedule, median_pos: Tensor,
                     g_median: Tensor, grad: Tensor) -> None:
    """Adds the median depth's gradient to ``grad`` (M+1, N_GEO + C), in place.

    The median depth of a pixel is the intersection depth of one pair (its ``median_pos`` in the
    tile list), so its gradient reaches that pair only: evaluated here per pixel, instead of as a
    one-hot over every block. z = det / q_z where the 3D term wins (use3), else the centre depth.
    """
    t = bins.tile
    flat = torch.nonzero((median_pos >= 0) & (g_median != 0).reshape(median_pos.shape))
    if flat.numel() == 0:
        return
    k, pix = flat.unbind(1)
    tiles = schedule.tiles[k]
    entry = bins.offsets[tiles] + median_pos[k, pix]
    ids = bins.surfel_ids[entry]
    c = geo[ids]  # (n, N_GEO)
    dtype = geo.dtype
    x = ((tiles % bins.tiles_x) * t + pix % t).to(dtype) - c[:, 8]
    y = (torch.div(tiles, bins.tiles_x, rounding_mode="floor") * t
         + torch.div(pix, t, rounding_mode="floor")).to(dtype) - c[:, 9]
    qx = c[:, 0] * x + c[:, 1] * y
    qy = c[:, 2] * x + c[:, 3] * y
    rq = torch.reciprocal(c[:, 6] + c[:, 4] * x + c[:, 5] * y).clamp_(-RQ_CLAMP, RQ_CLAMP)
    rho3 = ((qx * rq) ** 2 + (qy * rq) ** 2).clamp_max(PARALLEL_RATIO)
    use3 = (rho3 <= 2.0 * (x * x + y * y)).to(dtype)
    dz = g_median[k, pix]
    dz3 = dz * use3
    z3 = c[:, 7] * rq
    gqz = -dz3 * z3 * rq
    # columns: A20, A21, qzc, det, cx, cy, zc (GEO_COLUMNS 4..10); z does not depend on the rest
    d = torch.zeros(ids.shape[0], grad.shape[1], dtype=dtype, device=geo.device)
    d[:, 4] = gqz * x
    d[:, 5] = gqz * y
    d[:, 6] = gqz
    d[:, 7] = dz3 * rq
    d[:, 8] = -c[:, 4] * gqz
    d[:, 9] = -c[:, 5] * gqz
    d[:, 10] = dz - dz3
    grad.index_add_(0, ids, d)
