"""The pixels of one training step where the masked render or the masked photo can differ from the background.

Outside the pixels where a surfel contributes (rendered alpha > 0), where a kept instance's amodal or
visible mask lies, or where the mask loss's boundary band runs, the masked render and the masked
photo of Eqs. 1-3 (:mod:`moomins.masking`) are both the step's background colour, and every loss
term has a known value there: L1 0, SSIM 1 (its 11x11 window sees two equal constant images once
it lies 5 px clear of the domain), the mask BCE -log(1 - eps), the normal consistency 1, the
distortion 0. No gradient from those pixels reaches a parameter either: the rasterizer passes a
pixel's gradient only to the surfels that contribute to it, and there are none. So the loss and its
gradients are computed exactly, up to the order of the sums, on a :class:`PixelDomain` plus a
constant for the rest (:mod:`moomins.pixel_losses`). On the demo scene a domain holds 16-24 % of
the image and the 11x11 windows that reach it cover 31-50 % (measured over training items).

A domain is a list of flat row-major pixel indices; per-pixel values live in arrays (n, D) in
that order, and one extra "constant slot" n stands for every pixel outside the domain (the
background colour, zero depth). :meth:`PixelDomain.tiles` gives the square tiles that cover every
pixel within a radius of the domain, each with the slots of its halo, for the windowed terms.
Imports only torch and :mod:`moomins.geometry`: the losses and the masking use it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from moomins import geometry


class _GatherRows(torch.autograd.Function):
    """``table.index_select(0, index)`` for UNIQUE indices, whose backward copies each row's gradient
    back (``index_copy_``) instead of accumulating it (``index_add_``, index_select's own backward):
    exact, since no two rows share an index, and measured 2-3x faster for rows of 4-11 floats."""

    @staticmethod
    def forward(ctx, table: Tensor, index: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(index)
        ctx.rows = table.shape[0]
        return table.index_select(0, index)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        (index,) = ctx.saved_tensors
        return grad.new_zeros((ctx.rows,) + tuple(grad.shape[1:])).index_copy_(0, index, grad), None


def gather_rows(table: Tensor, index: Tensor) -> Tensor:
    """``table.index_select(0, index)`` (differentiable) for indices that are all different."""
    return _GatherRows.apply(table, index)


@functools.lru_cache(maxsize=4)
def _ray_table(k: tuple[float, ...], height: int, width: int, dtype: torch.dtype, device: str) -> Tensor:
    """(H * W, 3) :func:`moomins.geometry.pixel_rays` of the intrinsics with entries ``k`` (row-major)."""
    K = torch.tensor(k, dtype=dtype, device=device).view(3, 3)
    return geometry.pixel_rays(K, height, width).reshape(-1, 3)


def pixel_rays(K: Tensor, index: Tensor, height: int, width: int) -> Tensor:
    """K^-1 (x, y, 1) (n, 3) at the pixels with row-major flat indices ``index`` (n,) of an ``height`` x
    ``width`` image: the rows of :func:`moomins.geometry.pixel_rays` (the same values).

    The table is computed once per intrinsics and image size (K is fixed for a run): a step asked
    for rays six times, and each time inverted K and multiplied (n, 3) pixel coordinates by it,
    measured ~6 % of a demo step; a gather of the table's rows is a fraction of that.
    """
    table = _ray_table(tuple(K.detach().reshape(-1).tolist()), int(height), int(width), K.dtype, str(K.device))
    return table.index_select(0, index)


def reflect_index(i: Tensor, size: int) -> Tensor:
    """Indices beyond [0, size) mirrored about the border pixels (torch's "reflect" padding: -1 -> 1)."""
    i = torch.where(i < 0, -i, i)
    return torch.where(i >= size, 2 * (size - 1) - i, i)


@dataclass
class TilePatches:
    """Square ``tile`` x ``tile`` tiles that cover every pixel within ``radius`` of a domain, each
    with a halo of ``radius`` pixels: the slots (t, P, P), P = tile + 2 radius, of every patch
    pixel in the domain's arrays (the constant slot outside it; mirrored at the image border, as
    torch's "reflect" padding), which tile pixels lie inside the image (t, tile, tile), and the
    tiles' first pixels (t, 2) (row, column)."""

    slots: Tensor
    inside: Tensor
    origins: Tensor
    tile: int
    radius: int

    @property
    def count(self) -> int:
        """The tiles' pixels that lie inside the image."""
        return int(self.inside.sum())


@dataclass
class PixelDomain:
    """Row-major flat indices (n,) of the pixels of an ``height`` x ``width`` image that a step
    computes per pixel (see the module docstring); ``full`` when they are every pixel in order."""

    index: Tensor
    height: int
    width: int
    full: bool = False
    _slots: Optional[Tensor] = field(default=None, repr=False)

    @classmethod
    def of(cls, mask: Tensor) -> "PixelDomain":
        """The pixels where ``mask`` (H, W) bool is True."""
        height, width = mask.shape
        return cls(torch.nonzero(mask.reshape(-1)).squeeze(1), int(height), int(width))

    @classmethod
    def everywhere(cls, height: int, width: int, device: torch.device | str = "cpu") -> "PixelDomain":
        """Every pixel, in row-major order."""
        return cls(torch.arange(height * width, device=device), int(height), int(width), full=True)

    @property
    def n(self) -> int:
        return int(self.index.numel())

    @property
    def size(self) -> int:
        """H * W."""
        return self.height * self.width

    def gather(self, image: Tensor) -> Tensor:
        """(H, W, D) -> (n, D): the domain's pixels of an image (differentiable)."""
        rows = image.reshape(self.size, -1)
        return rows if self.full else gather_rows(rows, self.index)

    def scatter(self, values: Tensor, fill: Tensor | float = 0.0) -> Tensor:
        """(n, D) -> (H, W, D): the image holding ``values`` on the domain and ``fill`` (D,) elsewhere."""
        if self.full:
            return values.reshape(self.height, self.width, -1)
        image = torch.as_tensor(fill, dtype=values.dtype, device=values.device)
        image = image.expand(self.size, values.shape[1]).clone()
        return image.index_put((self.index,), values).reshape(self.height, self.width, -1)

    def slots(self) -> Tensor:
        """(H * W,) long: each pixel's position in the domain's arrays, n (the constant slot) outside."""
        if self._slots is None:
            slots = torch.full((self.size,), self.n, dtype=torch.long, device=self.index.device)
            self._slots = slots.index_put_((self.index,), torch.arange(self.n, device=self.index.device))
        return self._slots

    def mask(self) -> Tensor:
        """(H, W) bool: the domain as an image."""
        return (self.slots() < self.n).reshape(self.height, self.width)

    def pixel_xy(self) -> tuple[Tensor, Tensor]:
        """Column x (n,) and row y (n,) of every domain pixel (long)."""
        return self.index % self.width, torch.div(self.index, self.width, rounding_mode="floor")

    def neighbour_slots(self) -> tuple[Tensor, Tensor]:
        """The slots (4, n) of every domain pixel's neighbours (x - 1, x + 1, y - 1, y + 1), and which
        pixels (n,) bool lie off the image border (a border pixel's neighbours are the constant slot)."""
        x, y = self.pixel_xy()
        interior = (x > 0) & (x < self.width - 1) & (y > 0) & (y < self.height - 1)
        flat = torch.where(interior, self.index, torch.zeros_like(self.index))
        offsets = torch.tensor([-1, 1, -self.width, self.width], device=flat.device)
        neighbours = self.slots()[(flat[None, :] + offsets[:, None]).reshape(-1)].view(4, -1)
        return torch.where(interior[None], neighbours, torch.full_like(neighbours, self.n)), interior

    def tiles(self, tile: int, radius: int) -> TilePatches:
        """The :class:`TilePatches` of the tiles that hold a pixel within ``radius`` of the domain."""
        h, w, device = self.height, self.width, self.index.device
        rows, cols = -(-h // tile), -(-w // tile)
        # Domain pixels in every tile's square grown by the radius, from the summed-area table
        # (two cumulative sums instead of a max-pool dilation of every pixel).
        table = F.pad(self.mask().to(torch.int32).cumsum(0).cumsum(1), (1, 0, 1, 0))
        y0 = (torch.arange(rows, device=device) * tile - radius).clamp(0, h)
        y1 = (torch.arange(rows, device=device) * tile + tile + radius).clamp(0, h)
        x0 = (torch.arange(cols, device=device) * tile - radius).clamp(0, w)
        x1 = (torch.arange(cols, device=device) * tile + tile + radius).clamp(0, w)
        count = (table[y1][:, x1] - table[y0][:, x1] - table[y1][:, x0] + table[y0][:, x0])
        ty, tx = torch.nonzero(count, as_tuple=True)
        span = torch.arange(tile + 2 * radius, device=device) - radius
        ys = reflect_index(ty[:, None] * tile + span[None], h)
        xs = reflect_index(tx[:, None] * tile + span[None], w)
        slots = self.slots()[(ys[:, :, None] * w + xs[:, None, :]).reshape(-1)].view(ty.numel(), span.numel(), -1)
        inner = torch.arange(tile, device=device)
        inside = ((ty[:, None] * tile + inner) < h)[:, :, None] & ((tx[:, None] * tile + inner) < w)[:, None, :]
        return TilePatches(slots, inside, torch.stack([ty, tx], dim=1) * tile, int(tile), int(radius))


__all__ = ["PixelDomain", "TilePatches", "gather_rows", "pixel_rays", "reflect_index"]
