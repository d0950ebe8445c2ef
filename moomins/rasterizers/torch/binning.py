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
from moomins.rasterizers.torch.parallel import ChunkWorkers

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
    table, rows = _row_coefficients(proj, ids, box_all.index_select(0, keep))

    def spans(i: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        j = slice(i, i + _BIN_CHUNK)
        return _spans_of(ids[j], table[:, j], rows[:, j], tile)

    starts = range(0, ids.shape[0], _BIN_CHUNK)
    parts = workers.map(spans, starts) if workers is not None else [spans(i) for i in starts]
    if not parts:
        empty = torch.zeros(0, dtype=torch.int64, device=order.device)
        return empty, empty, empty, empty
    return tuple(torch.cat(column) for column in zip(*parts))  # type: ignore[return-value]


def _spans_of(ids: Tensor, table: Tensor, rows: Tensor, tile: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``_tile_row_spans`` for one chunk: table (10, S) float32, rows (2, S) int64 [y0, y1)."""
    device = ids.device
    y0, y1 = rows.unbind(0)
    rows_per = y1 - y0
    owner = repeat_index(rows_per)
    first_row = torch.cumsum(rows_per, 0) - rows_per
    y = (y0 - first_row).index_select(0, owner) + torch.arange(owner.shape[0], device=device)
    k0, k1, d0, d1, d2, cx, cy, r2, x_min, x_max = table.index_select(1, owner)
    dy = y.to(table.dtype).sub_(cy)
    # Splat ellipse: centre line k0 + k1 dy, half-width^2 d0 + d1 dy + d2 dy^2; low-pass disc:
    # half-width^2 r2 - dy^2. A negative half-width^2 (the row misses it) gives NaN through sqrt,
    # which fmin/fmax ignore; a row that misses both stays NaN and is dropped below.
    centre = k1.mul_(dy).add_(k0)
    half = d2.mul_(dy).add_(d1).mul_(dy).add_(d0).sqrt_()
    disc = r2.sub_(dy.mul_(dy)).sqrt_()
    lo = torch.fmin(centre - half, cx - disc)
    hi = torch.fmax(centre.add_(half), cx.add_(disc))
    x_lo = lo.sub_(INTERVAL_MARGIN_PX).ceil_().clamp_min_(x_min)
    x_hi = hi.add_(INTERVAL_MARGIN_PX).floor_().clamp_max_(x_max)
    hit = torch.nonzero(x_hi >= x_lo).squeeze(1)  # rows where some pixel can reach 1/255
    owner, y = owner.index_select(0, hit), y.index_select(0, hit)
    inv_tile = 1.0 / tile
    tx_lo = x_lo.index_select(0, hit).mul_(inv_tile).floor_().to(torch.int64)
    tx_hi = x_hi.index_select(0, hit).mul_(inv_tile).floor_().to(torch.int64)

    # Merge the rows of one tile row: the hull of their intervals, per (surfel, tile row).
    first_tile_row = torch.div(y0, tile, rounding_mode="floor")
    n_tile_rows = torch.div(y1 - 1, tile, rounding_mode="floor") - first_tile_row + 1
    slot_base = torch.cumsum(n_tile_rows, 0) - n_tile_rows
    slot = (slot_base - first_tile_row).index_select(0, owner) + torch.div(y, tile, rounding_mode="floor")
    n_slots = int(n_tile_rows.sum())
    lo_t = torch.full((n_slots,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=device)
    hi_t = torch.full((n_slots,), -1, dtype=torch.int64, device=device)
    lo_t.scatter_reduce_(0, slot, tx_lo, "amin")
    hi_t.scatter_reduce_(0, slot, tx_hi, "amax")
    used = torch.nonzero(hi_t >= 0).squeeze(1)
    slot_owner = repeat_index(n_tile_rows).index_select(0, used)
    slot_row = (first_tile_row - slot_base).index_select(0, slot_owner) + used
    return ids.index_select(0, slot_owner), slot_row, lo_t.index_select(0, used), hi_t.index_select(0, used) + 1


# rho_cut is inflated by this relative amount for the float32 row arithmetic: the solved
# footprint is then a hair larger than the exact one, never smaller (rounding stays conservative).
_RHO_SLACK = 1e-4


def _row_coefficients(proj: ProjectedSurfels, ids: Tensor, box: Tensor) -> tuple[Tensor, Tensor]:
    """Per surfel: the row-interval table (10, S) float32 and the rows to visit (2, S) int64.

    With q = h_u x h_v linear in the pixel, written about the centre as
    q = x' col_x + y' col_y + q_c (col_x = T_v x T_w, col_y = T_w x T_u, q_c = q at the centre),
    the ellipse rho_3d <= rho_cut is q_x^2 + q_y^2 - rho_cut q_z^2 <= 0: on row y' the quadratic
    a x'^2 + 2 b x' + c <= 0 with b = b1 y' + b0, c = c2 y'^2 + 2 c1 y' + c0. Its interval has
    centre -b/a (linear in y') and half-width^2 (b^2 - a c)/a^2 (quadratic in y'); both are
    expanded here in float64, so a row costs a few float32 operations. Table rows: k0 (centre at
    y' = 0, absolute x), k1, d0, d1, d2 (half-width^2 coefficients), c_x, c_y, r2 = rho_cut/2
    (the low-pass disc), x_min, x_max (the box's pixel columns). Rows to visit: those where the
    ellipse or the disc has a real interval, within the box. Where a <= 0 the region is unbounded
    along rows (an ellipse reaching behind the camera): every row and column of the box is kept.
    """
    f64 = torch.float64
    t = proj.ray_transforms.detach().reshape(-1, 9).index_select(0, ids).to(f64).T.contiguous()
    tu, tv, tw = t[0:3], t[3:6], t[6:9]

    def cross(p: Tensor, q: Tensor) -> Tensor:
        return torch.stack([p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]])

    col_x, col_y, col_1 = cross(tv, tw), cross(tw, tu), cross(tu, tv)
    centre = proj.centers.detach().index_select(0, ids).to(f64).T.contiguous()
    q_c = centre[0] * col_x + centre[1] * col_y + col_1
    rho_cut = proj.rho_cut.index_select(0, ids).to(f64).clamp_min(0.0) * (1.0 + _RHO_SLACK) + _RHO_SLACK

    def form(p: Tensor, q: Tensor) -> Tensor:
        return p[0] * q[0] + p[1] * q[1] - rho_cut * p[2] * q[2]

    a, b1, b0 = form(col_x, col_x), form(col_x, col_y), form(col_x, q_c)
    c2, c1, c0 = form(col_y, col_y), form(col_y, q_c), form(q_c, q_c)
    bounded = a > 0
    inv_a = 1.0 / torch.where(bounded, a, torch.ones_like(a))
    k0, k1 = -b0 * inv_a, -b1 * inv_a
    d2 = (b1 * b1 - a * c2) * inv_a * inv_a
    d1 = 2.0 * (b1 * b0 - a * c1) * inv_a * inv_a
    d0 = (b0 * b0 - a * c0) * inv_a * inv_a
    huge = torch.full_like(a, 1e12)
    zero = torch.zeros_like(a)
    k0, k1 = torch.where(bounded, k0, zero), torch.where(bounded, k1, zero)
    d0 = torch.where(bounded, d0, huge)
    d1, d2 = torch.where(bounded, d1, zero), torch.where(bounded, d2, zero)
    # Rows: where d0 + d1 y' + d2 y'^2 >= 0 (d2 < 0 for a bounded ellipse) or |y'| <= sqrt(r2).
    r2 = rho_cut / 2.0
    disc_y = torch.sqrt(r2)
    root = torch.sqrt((d1 * d1 - 4.0 * d2 * d0).clamp_min(0.0))
    closed = bounded & (d2 < 0)
    safe = torch.where(closed, 2.0 * d2, -torch.ones_like(d2))
    e_lo = torch.where(closed, (-d1 + root) / safe, torch.full_like(a, -1e12))
    e_hi = torch.where(closed, (-d1 - root) / safe, torch.full_like(a, 1e12))
    empty = closed & (d1 * d1 - 4.0 * d2 * d0 < 0)  # the ellipse has no row at all
    e_lo = torch.where(empty, torch.full_like(a, 1e12), e_lo)
    e_hi = torch.where(empty, torch.full_like(a, -1e12), e_hi)
    y_lo = torch.minimum(e_lo, -disc_y) + centre[1]
    y_hi = torch.maximum(e_hi, disc_y) + centre[1]
    box = box.to(torch.int64)
    row0 = torch.ceil(y_lo - INTERVAL_MARGIN_PX).clamp(-1e9, 1e9).to(torch.int64)
    row1 = torch.floor(y_hi + INTERVAL_MARGIN_PX).clamp(-1e9, 1e9).to(torch.int64) + 1
    row0 = torch.maximum(row0, box[:, 1])
    row1 = torch.maximum(torch.minimum(row1, box[:, 3]), row0)
    table = torch.stack([k0 + centre[0], k1, d0, d1, d2, centre[0], centre[1], r2,
                         box[:, 0].to(f64), (box[:, 2] - 1).to(f64)]).to(torch.float32)
    return table.contiguous(), torch.stack([row0, row1]).contiguous()


__all__ = ["TileBins", "bin_surfels", "repeat_index"]
