"""Binning of projected surfels into small square tiles, each tile's list in compositing order.

The torch backend evaluates pairs tile by tile: a tile of ``t x t`` pixels against the surfels
whose footprint can reach it. Small tiles (4 x 4 by default, against 2DGS's 16 x 16) keep the
evaluated pairs close to the surfels' real footprints; the per-tile bookkeeping stays cheap
because it is done once per (surfel, tile) entry, not per pixel.

A surfel's tiles come from its exact footprint, row by row: for every pixel row its box covers,
the interval of pixel centres where alpha can reach 1/255 is solved in closed form (a quadratic
for the splat ellipse rho_3d <= rho_cut, a circle for the low-pass disc rho_2d <= rho_cut), the
intervals of a tile row are merged, and only the tiles they touch are listed. This is
conservative (intervals are widened by a small margin) so no contributing pair is ever lost;
pairs inside a listed tile that cannot contribute are rejected later by the exact test.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from moomins.rasterizers.projection import ProjectedSurfels
from moomins.rasterizers.torch_parallel import ChunkWorkers

# Widening of the solved row intervals, in pixels: absorbs float rounding of the closed form.
INTERVAL_MARGIN_PX = 0.05


@dataclass
class TileBins:
    """Per-tile surfel lists. E = number of (surfel, tile) entries.

    tile (int): tile side in pixels; tiles_x, tiles_y: the tile grid (covers the image, the last
        row/column may reach past it).
    surfel_ids (E,) int64: entries grouped by tile (ascending tile id), inside a tile in
        compositing order (ascending centre depth, ties by index).
    offsets (T,) int64, counts (T,) int64: each tile's slice of ``surfel_ids``.
    """

    tile: int
    tiles_x: int
    tiles_y: int
    surfel_ids: Tensor
    offsets: Tensor
    counts: Tensor

    @property
    def n_entries(self) -> int:
        return int(self.surfel_ids.shape[0])


def bin_surfels(proj: ProjectedSurfels, width: int, height: int, tile: int = 4,
                workers: Optional[ChunkWorkers] = None) -> TileBins:
    """Tile lists of the visible surfels of ``proj`` (see the module docstring); chunks of
    surfels are solved on ``workers`` (default: the calling thread)."""
    device = proj.bboxes.device
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    # Spans come out in compositing order (surfel rank, then tile row), so a stable sort of the
    # entries by tile id leaves every tile's list in compositing order.
    surfel, tile_row, tx0, tx1 = _tile_row_spans(proj, tile, workers)
    lengths = tx1 - tx0
    span_of_entry = repeat_index(lengths)
    first_entry = torch.cumsum(lengths, 0) - lengths
    tile_id = ((tile_row * tiles_x + tx0 - first_entry).index_select(0, span_of_entry)
               + torch.arange(span_of_entry.shape[0], device=device))
    n_tiles = tiles_x * tiles_y
    # Small keys sort fastest (the CPU sort of int16 is several times quicker than int64's).
    key_dtype = torch.int16 if n_tiles < 2**15 else (torch.int32 if n_tiles < 2**31 else torch.int64)
    perm = torch.sort(tile_id.to(key_dtype), stable=True).indices
    surfel_ids = surfel.index_select(0, span_of_entry.index_select(0, perm))
    counts = torch.bincount(tile_id, minlength=n_tiles)
    offsets = torch.cumsum(counts, 0) - counts
    return TileBins(tile, tiles_x, tiles_y, surfel_ids, offsets, counts)


def repeat_index(lengths: Tensor) -> Tensor:
    """(sum(lengths),) int64: i repeated lengths[i] times (``repeat_interleave(arange)``, faster).

    Marks each non-empty segment's start with the jump from the previous non-empty segment's
    index, then integrates the marks.
    """
    lengths = lengths.to(torch.int64)
    total = int(lengths.sum())
    marks = torch.zeros(total, dtype=torch.int64, device=lengths.device)
    nonempty = torch.nonzero(lengths > 0).squeeze(1)
    if nonempty.numel() == 0:
        return marks
    starts = (torch.cumsum(lengths, 0) - lengths)[nonempty]
    marks[starts] = torch.diff(nonempty, prepend=nonempty.new_zeros(1))
    return torch.cumsum(marks, 0)


# Surfels per binning step: keeps the per-row float64 arrays (~10 rows per surfel) in cache.
_BIN_CHUNK = 4096


def _tile_row_spans(proj: ProjectedSurfels, tile: int,
                    workers: Optional[ChunkWorkers] = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per visible surfel (in compositing order) and tile row it reaches: tile columns [tx0, tx1).

    Returns (surfel, tile_row, tx0, tx1), each (S,) int64, in compositing order then tile row.
    """
    order = proj.order
    box_all = proj.bboxes.index_select(0, order)
    live = (proj.visible.index_select(0, order) & (box_all[:, 2] > box_all[:, 0])
            & (box_all[:, 3] > box_all[:, 1]))
    keep = torch.nonzero(live).squeeze(1)
    ids = order.index_select(0, keep)  # visible surfels in compositing order
    box = box_all.index_select(0, keep).T.contiguous()  # (4, S): x0, y0, x1, y1
    coef = _row_coefficients(proj, ids)  # (9, S) float64
    def spans(i: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return _spans_of(ids[i:i + _BIN_CHUNK], box[:, i:i + _BIN_CHUNK], coef[:, i:i + _BIN_CHUNK], tile)

    starts = range(0, ids.shape[0], _BIN_CHUNK)
    parts = workers.map(spans, starts) if workers is not None else [spans(i) for i in starts]
    if not parts:
        empty = torch.zeros(0, dtype=torch.int64, device=order.device)
        return empty, empty, empty, empty
    return tuple(torch.cat(column) for column in zip(*parts))  # type: ignore[return-value]


def _spans_of(ids: Tensor, box: Tensor, coef: Tensor, tile: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``_tile_row_spans`` for one chunk of surfels (box (4,S), coef (9,S))."""
    device = ids.device
    f64 = torch.float64
    box_x0, box_y0, box_x1, box_y1 = box.unbind(0)
    rows_per = box_y1 - box_y0
    owner = repeat_index(rows_per)
    first_row = torch.cumsum(rows_per, 0) - rows_per
    y = (box_y0 - first_row).index_select(0, owner) + torch.arange(owner.shape[0], device=device)
    inv_a, b1, b0, c2, c1, c0, cx, cy, half2 = (row.index_select(0, owner) for row in coef)
    dy = y.to(f64).sub_(cy)
    # Splat ellipse on this row: a x'^2 + 2 b x' + c <= 0 with x' = x - c_x. A negative
    # discriminant (row misses the ellipse) or a row outside the disc gives NaN through sqrt,
    # and fmin/fmax then ignore that part; a row missing both stays NaN and is dropped below.
    b = b1.mul_(dy).add_(b0)
    c = c2.mul_(dy).add_(c1, alpha=2.0).mul_(dy).add_(c0)
    root = torch.mul(b, b).sub_(c.div_(inv_a)).sqrt_()
    half = half2.sub_(dy.mul_(dy)).sqrt_()  # low-pass disc 2 |(x, y) - c|^2 <= rho_cut
    lo = torch.fmin(torch.add(b, root).mul_(inv_a).neg_(), half.neg()).add_(cx)
    hi = torch.fmax(root.sub_(b).mul_(inv_a), half).add_(cx)
    x_lo = lo.sub_(INTERVAL_MARGIN_PX).ceil_().clamp_min_(box_x0.index_select(0, owner).to(f64))
    x_hi = hi.add_(INTERVAL_MARGIN_PX).floor_().clamp_max_(box_x1.index_select(0, owner).to(f64) - 1)
    hit = torch.nonzero(x_hi >= x_lo).squeeze(1)  # rows where some pixel can reach 1/255
    owner, y = owner.index_select(0, hit), y.index_select(0, hit)
    tx_lo = torch.div(x_lo.index_select(0, hit), tile, rounding_mode="floor").to(torch.int64)
    tx_hi = torch.div(x_hi.index_select(0, hit), tile, rounding_mode="floor").to(torch.int64)

    # Merge the rows of one tile row: the hull of their intervals, per (surfel, tile row).
    first_tile_row = torch.div(box_y0, tile, rounding_mode="floor")
    n_tile_rows = torch.div(box_y1 - 1, tile, rounding_mode="floor") - first_tile_row + 1
    slot_base = torch.cumsum(n_tile_rows, 0) - n_tile_rows
    slot = ((slot_base - first_tile_row).index_select(0, owner)
            + torch.div(y, tile, rounding_mode="floor"))
    n_slots = int(n_tile_rows.sum())
    lo_t = torch.full((n_slots,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=device)
    hi_t = torch.full((n_slots,), -1, dtype=torch.int64, device=device)
    lo_t.scatter_reduce_(0, slot, tx_lo, "amin")
    hi_t.scatter_reduce_(0, slot, tx_hi, "amax")
    used = torch.nonzero(hi_t >= 0).squeeze(1)
    slot_owner = repeat_index(n_tile_rows).index_select(0, used)
    slot_row = (first_tile_row - slot_base).index_select(0, slot_owner) + used
    return ids.index_select(0, slot_owner), slot_row, lo_t.index_select(0, used), hi_t.index_select(0, used) + 1


def _row_coefficients(proj: ProjectedSurfels, ids: Tensor) -> Tensor:
    """(9, S) float64 per surfel: 1/a, b1, b0, c2, c1, c0, c_x, c_y, rho_cut / 2.

    With q = h_u x h_v linear in the pixel, written about the centre as
    q = x' col_x + y' col_y + q_c (col_x = T_v x T_w, col_y = T_w x T_u, q_c = q at the centre),
    the ellipse rho_3d <= rho_cut is q_x^2 + q_y^2 - rho_cut q_z^2 <= 0, i.e. on row y' the
    quadratic a x'^2 + 2 b x' + c <= 0 with b = b1 y' + b0 and c = c2 y'^2 + 2 c1 y' + c0.
    """
    f64 = torch.float64
    t = proj.ray_transforms.detach().reshape(-1, 9).index_select(0, ids).to(f64).T.contiguous()
    tu, tv, tw = t[0:3], t[3:6], t[6:9]

    def cross(p: Tensor, q: Tensor) -> Tensor:
        return torch.stack([p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]])

    col_x, col_y, col_1 = cross(tv, tw), cross(tw, tu), cross(tu, tv)
    centre = proj.centers.detach().index_select(0, ids).to(f64).T.contiguous()
    q_c = centre[0] * col_x + centre[1] * col_y + col_1
    rho_cut = proj.rho_cut.index_select(0, ids).to(f64).clamp_min(0.0)

    def form(p: Tensor, q: Tensor) -> Tensor:
        return p[0] * q[0] + p[1] * q[1] - rho_cut * p[2] * q[2]

    a = form(col_x, col_x)
    coef = torch.stack([
        a, form(col_x, col_y), form(col_x, q_c), form(col_y, col_y), form(col_y, q_c), form(q_c, q_c),
        centre[0], centre[1], rho_cut / 2.0,
    ])
    # a <= 0: the region is unbounded along rows (an ellipse reaching behind the camera). Such a
    # surfel keeps every row of its box whole: a = 1, b = 0, c = -huge gives the interval (-huge, huge).
    unbounded = ~(a > 0)
    if bool(unbounded.any()):
        patch = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, -1e300], dtype=f64, device=a.device)
        coef[:6] = torch.where(unbounded[None, :], patch[:, None], coef[:6])
    coef[0] = 1.0 / coef[0]  # rows use 1 / a
    return coef


__all__ = ["TileBins", "bin_surfels", "repeat_index"]
