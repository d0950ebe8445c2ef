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

import torch
from torch import Tensor

from moomins.rasterizers.projection import ProjectedSurfels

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


def bin_surfels(proj: ProjectedSurfels, width: int, height: int, tile: int = 4) -> TileBins:
    """Tile lists of the visible surfels of ``proj`` (see the module docstring)."""
    device = proj.bboxes.device
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    # Spans come out in compositing order (surfel rank, then tile row), so a stable sort of the
    # entries by tile id leaves every tile's list in compositing order.
    surfel, tile_row, tx0, tx1 = _tile_row_spans(proj, tile)
    lengths = tx1 - tx0
    span_of_entry = repeat_index(lengths)
    first_entry = torch.cumsum(lengths, 0) - lengths
    local = torch.arange(span_of_entry.shape[0], device=device) - first_entry[span_of_entry]
    tile_id = tile_row[span_of_entry] * tiles_x + tx0[span_of_entry] + local
    n_tiles = tiles_x * tiles_y
    # Small keys sort fastest (the CPU sort of int16 is several times quicker than int64's).
    key_dtype = torch.int16 if n_tiles < 2**15 else (torch.int32 if n_tiles < 2**31 else torch.int64)
    perm = torch.sort(tile_id.to(key_dtype), stable=True).indices
    surfel_ids = surfel[span_of_entry][perm]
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


def _tile_row_spans(proj: ProjectedSurfels, tile: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per visible surfel (in compositing order) and tile row it reaches: tile columns [tx0, tx1).

    Returns (surfel, tile_row, tx0, tx1), each (S,) int64. Float64 on the surfel rows (few).
    """
    device = proj.bboxes.device
    order = proj.order
    box_all = proj.bboxes[order]
    live = proj.visible[order] & (box_all[:, 2] > box_all[:, 0]) & (box_all[:, 3] > box_all[:, 1])
    ids = order[live]  # visible surfels in compositing order
    box = box_all[live]
    # Per surfel: q = x col_x + y col_y + col_1 with col_x = T_v x T_w, col_y = T_w x T_u,
    # col_1 = T_u x T_v (the homogeneous-plane intersection, linear in the pixel).
    ray = proj.ray_transforms.detach()[ids].to(torch.float64)
    tu, tv, tw = ray[:, 0], ray[:, 1], ray[:, 2]
    col_x = torch.linalg.cross(tv, tw, dim=-1)
    col_y = torch.linalg.cross(tw, tu, dim=-1)
    col_1 = torch.linalg.cross(tu, tv, dim=-1)
    centre = proj.centers.detach()[ids].to(torch.float64)
    rho_cut = proj.rho_cut[ids].to(torch.float64).clamp_min(0.0)

    rows_per = box[:, 3] - box[:, 1]
    owner = repeat_index(rows_per)
    first_row = torch.cumsum(rows_per, 0) - rows_per
    y = box[owner, 1] + torch.arange(owner.shape[0], device=device) - first_row[owner]
    lo, hi = _row_interval(col_x[owner], y.to(torch.float64)[:, None] * col_y[owner] + col_1[owner],
                           centre[owner], rho_cut[owner], y.to(torch.float64))
    x_lo = torch.ceil(lo - INTERVAL_MARGIN_PX).clamp_min(box[owner, 0].to(torch.float64))
    x_hi = torch.floor(hi + INTERVAL_MARGIN_PX).clamp_max(box[owner, 2].to(torch.float64) - 1)
    hit = x_hi >= x_lo  # some pixel centre of this row can reach alpha >= 1/255
    owner, y = owner[hit], y[hit]
    x_lo, x_hi = x_lo[hit].to(torch.int64), x_hi[hit].to(torch.int64)

    # Merge the rows of one tile row: the hull of their intervals, per (surfel, tile row).
    first_tile_row = torch.div(box[:, 1], tile, rounding_mode="floor")
    n_tile_rows = torch.div(box[:, 3] - 1, tile, rounding_mode="floor") - first_tile_row + 1
    slot_base = torch.cumsum(n_tile_rows, 0) - n_tile_rows
    slot = slot_base[owner] + torch.div(y, tile, rounding_mode="floor") - first_tile_row[owner]
    n_slots = int(n_tile_rows.sum())
    tx_lo = torch.full((n_slots,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=device)
    tx_hi = torch.full((n_slots,), -1, dtype=torch.int64, device=device)
    tx_lo.scatter_reduce_(0, slot, torch.div(x_lo, tile, rounding_mode="floor"), "amin")
    tx_hi.scatter_reduce_(0, slot, torch.div(x_hi, tile, rounding_mode="floor"), "amax")
    used = tx_hi >= 0
    slot_owner = repeat_index(n_tile_rows)
    slot_row = first_tile_row[slot_owner] + torch.arange(n_slots, device=device) - slot_base[slot_owner]
    return ids[slot_owner[used]], slot_row[used], tx_lo[used], tx_hi[used] + 1


def _row_interval(
    slope: Tensor, offset: Tensor, centre: Tensor, rho_cut: Tensor, y: Tensor
) -> tuple[Tensor, Tensor]:
    """Hull of the pixel-centre x on row y where rho_3d <= rho_cut or rho_2d <= rho_cut.

    q(x) = offset + x slope (R,3). The splat ellipse q_x^2 + q_y^2 - rho_cut q_z^2 <= 0 is, on a
    row, a x^2 + 2 b x + c <= 0. Where a <= 0 the region is unbounded along the row (an ellipse
    reaching behind the camera): the whole row is kept. Returns (lo, hi), each (R,), possibly
    +inf/-inf (empty) or -inf/+inf (whole row).
    """
    weights = torch.stack([torch.ones_like(rho_cut), torch.ones_like(rho_cut), -rho_cut], dim=-1)
    a = (weights * slope * slope).sum(-1)
    b = (weights * slope * offset).sum(-1)
    c = (weights * offset * offset).sum(-1)
    disc = b * b - a * c
    bounded = a > 0
    safe_a = torch.where(bounded, a, torch.ones_like(a))
    root = torch.sqrt(disc.clamp_min(0.0))
    inf = torch.full_like(a, float("inf"))
    has = disc >= 0
    lo3 = torch.where(bounded, torch.where(has, (-b - root) / safe_a, inf), -inf)
    hi3 = torch.where(bounded, torch.where(has, (-b + root) / safe_a, -inf), inf)
    # The low-pass disc: 2 |(x, y) - c|^2 <= rho_cut.
    dy = y - centre[:, 1]
    half2 = rho_cut / 2.0 - dy * dy
    half = torch.sqrt(half2.clamp_min(0.0))
    lo2 = torch.where(half2 >= 0, centre[:, 0] - half, inf)
    hi2 = torch.where(half2 >= 0, centre[:, 0] + half, -inf)
    return torch.minimum(lo3, lo2), torch.maximum(hi3, hi2)


__all__ = ["TileBins", "bin_surfels", "repeat_index"]
