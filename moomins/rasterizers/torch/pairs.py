"""Per-pair evaluation of the torch backend: a block of (n tiles, L list entries, P pixels).

The per-surfel parameters (``geo`` columns, :data:`GEO_COLUMNS`) are the homogeneous-plane
intersection written about the projected centre c: with (x', y') = (x, y) - c,
    q_x = A00 x' + A01 y',  q_y = A10 x' + A11 y',  q_z = qzc + A20 x' + A21 y',
where A's columns are T_v x T_w and T_w x T_u and qzc = det(M) / z_c (q at the centre is
(0, 0, det/z_c)); u = q_x/q_z, v = q_y/q_z and the intersection depth is det(M)/q_z. This is
algebraically the 2DGS definition (h_u x h_v is linear in the pixel); centring removes the
cancellation of large pixel coordinates, and the columns are scaled per surfel (ratios are
unchanged) so nothing overflows. Grazing pairs need no branch: rho_3d is clamped at 1e4 (with
1/q_z bounded), and a pair with rho_3d >= 1e4 either takes rho_2d or has alpha = 0, exactly as
with rho_3d = inf.

Speed notes (measured on the 2-core target): ops run on reused buffers, in place where possible
(fresh large allocations cost more than the arithmetic); masks are float tensors written by
comparisons with ``out=`` (bool masks and ``torch.where`` are several times slower); per-entry
values reach the pairs through one matmul (a broadcast multiply-add from (n, L, 1) costs several
times more); denormals are avoided by construction (they are ~100x slower on x86).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from moomins.rasterizers.base import ALPHA_MAX, PARALLEL_RATIO, T_STOP
from moomins.rasterizers.torch.binning import TileBins

GEO_COLUMNS = ("A00", "A01", "A10", "A11", "A20", "A21", "qzc", "det", "cx", "cy", "zc", "opacity")
N_GEO = len(GEO_COLUMNS)
RQ_CLAMP = 1e30  # bound on |1/q_z| (q is scaled to at most 1 per surfel): no inf, no NaN


def dummy_geo_row(dtype: torch.dtype, device: torch.device) -> Tensor:
    """(1, N_GEO) parameters of the padding surfel: opacity 0, so it never contributes."""
    row = torch.zeros(1, N_GEO, dtype=dtype, device=device)
    row[0, GEO_COLUMNS.index("qzc")] = 1.0
    row[0, GEO_COLUMNS.index("zc")] = 1.0
    return row


class Workspace:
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


class Entries:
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
        # (N_GEO, n, L), each column contiguous: the per-entry arithmetic then runs on plain
        # contiguous arrays (strided column views made those small ops several times slower).
        self.cols = geo.index_select(0, self.ids.view(-1)).T.contiguous().view(N_GEO, n, length)
        self.col = {name: self.cols[i] for i, name in enumerate(GEO_COLUMNS)}
        t = bins.tile
        tile_x = (tiles % bins.tiles_x) * t
        tile_y = torch.div(tiles, bins.tiles_x, rounding_mode="floor") * t
        self.x0c = tile_x.to(geo.dtype)[:, None] - self.col["cx"]  # (n, L): x - c_x at dx = 0
        self.y0c = tile_y.to(geo.dtype)[:, None] - self.col["cy"]


class Pixels:
    """Pixel offsets of a t x t tile, p = dy * t + dx, and the basis of the affine planes."""

    def __init__(self, tile: int, dtype: torch.dtype, device: torch.device) -> None:
        offs = torch.arange(tile, dtype=dtype, device=device)
        self.dx = offs.repeat(tile)
        self.dy = offs.repeat_interleave(tile)
        ones = torch.ones_like(self.dx)
        self.basis = torch.stack([self.dx, self.dy, ones], 1)  # (P,3), for the backward's sums
        # Planes: value(p) = c0 + c1 dx + c2 dy + c3 * 2 (dx^2 + dy^2).
        self.planes = torch.stack([ones, self.dx, self.dy, 2.0 * (self.dx ** 2 + self.dy ** 2)])


def threshold_below(value: float, dtype: torch.dtype) -> float:
    """The largest number of ``dtype`` below ``value``: x > it  <=>  x >= value (for F.threshold)."""
    v = torch.tensor(value, dtype=dtype)
    return float(torch.nextafter(v, torch.zeros_like(v)))


# exp(-RHO_EXP_MAX / 2) * 1 < 1/255 by far, and stays a normal float32: clamping rho there keeps
# every alpha exact (such pairs are below 1/255 either way) and avoids denormals, which are
# ~100x slower on x86. Transmittance past the stop is floored likewise (it is never used).
_RHO_EXP_MAX = 150.0
_T_FLOOR = 1e-30


def evaluate(ws: Workspace, ent: Entries, pix: Pixels, near: float, t_start: Tensor,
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
    rq.reciprocal_().clamp_(-RQ_CLAMP, RQ_CLAMP)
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


__all__ = ["GEO_COLUMNS", "N_GEO", "RQ_CLAMP", "Entries", "Pixels", "Workspace", "dummy_geo_row",
           "evaluate", "threshold_below"]
