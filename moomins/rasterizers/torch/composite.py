"""Front-to-back compositing of binned surfels in vectorised torch (the backward pass, which
recomputes the blocks recorded here, is ``composite_backward``).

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

The pairs themselves are evaluated by ``pairs.evaluate``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from moomins.rasterizers.base import ALPHA_MIN, MEDIAN_T
from moomins.rasterizers.torch.binning import TileBins
from moomins.rasterizers.torch.pairs import Entries, Pixels, Workspace, evaluate, threshold_below
from moomins.rasterizers.torch.parallel import ChunkWorkers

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


__all__ = ["Block", "CompositeResult", "Schedule", "composite_forward"]
