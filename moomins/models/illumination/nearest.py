"""Exact B-nearest-probe search for many query points, accelerated by a voxel grid.

Each shaded pixel blends its B nearest light probes. A brute-force search (all V distances and a
top-k per pixel) costs about as much as the rest of the near-field shading on a CPU, so the
probes, which stay fixed between placements, get a grid over their bounding box: every voxel
stores the probes that can be among the B nearest of ANY point inside it. For a voxel with centre
c and half-diagonal h, and D_B(c) the B-th smallest probe distance from c, a point x in the voxel
has its B nearest within D_B(c) + h of x, hence within D_B(c) + 2 h of c; so the candidates
{p : |p - c| <= D_B(c) + 2 h} contain them (the search is exact, only smaller). Points outside
the grid fall back to the brute-force search.
"""

from __future__ import annotations

import torch
from torch import Tensor

_BOUND_SLACK = 1e-5  # relative to the grid extent: guards the bound against rounding


def brute_force_nearest(points: Tensor, positions: Tensor, k: int) -> Tensor:
    """Indices (n, k) of the k nearest of positions (V, 3) to each of points (n, 3), nearest first."""
    return torch.cdist(points, positions).topk(k, dim=-1, largest=False, sorted=True).indices


class NearestProbeGrid:
    """The B nearest of fixed positions (V, 3), for query points (n, 3).

    Args:
        positions: (V, 3) probe positions (copied; rebuild the grid when they move).
        k: B, the number of neighbours (<= V).
        resolution: voxels per axis (default 16).
        margin: the grid covers the positions' bounding box grown by this fraction of its size
            on every side (default 0.1); points outside use the brute-force search.
    """

    def __init__(self, positions: Tensor, k: int, resolution: int = 16, margin: float = 0.1) -> None:
        positions = positions.detach().clone()  # a snapshot: the caller compares it to detect moves
        self.positions = positions
        self.k = int(k)
        lo, hi = positions.amin(0), positions.amax(0)
        extent = (hi - lo).clamp_min(1e-6 * float((hi - lo).abs().max().clamp_min(1.0)))
        self.lo = lo - margin * extent
        self.cell = extent * (1.0 + 2.0 * margin) / resolution
        self.resolution = int(resolution)
        r = torch.arange(resolution, dtype=positions.dtype, device=positions.device) + 0.5
        grid = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)
        centres = self.lo + grid * self.cell
        dist = torch.cdist(centres, positions)
        d_k = dist.topk(self.k, dim=-1, largest=False).values[:, -1:]
        half_diagonal = 0.5 * self.cell.norm()
        slack = _BOUND_SLACK * float((self.cell * resolution).norm())
        candidate = dist <= d_k + 2.0 * half_diagonal + slack
        counts = candidate.sum(-1)
        self.width = int(counts.max())
        # Candidates per voxel, nearest to the centre first, padded with -1.
        order = torch.where(candidate, dist, torch.full_like(dist, float("inf"))).argsort(dim=-1)[:, : self.width]
        valid = torch.arange(self.width, device=positions.device)[None, :] < counts[:, None]
        self.table = torch.where(valid, order, torch.full_like(order, -1))
        self.positions_t = positions.T.contiguous()
        self.useful = self.width < positions.shape[0]  # otherwise the brute force is no slower

    def matches(self, positions: Tensor) -> bool:
        """Whether this grid was built for exactly these positions (same device, dtype and values)."""
        p = self.positions
        return p.device == positions.device and p.dtype == positions.dtype and torch.equal(p, positions)

    def __call__(self, points: Tensor) -> Tensor:
        """Indices (n, B) of the B nearest positions of points (n, 3), nearest first."""
        points = points.detach()
        if not self.useful:
            return brute_force_nearest(points, self.positions, self.k)
        rel = (points - self.lo) / self.cell
        voxel = rel.floor().long()
        inside = ((voxel >= 0) & (voxel < self.resolution)).all(-1)
        res = self.resolution
        voxel = voxel.clamp(0, res - 1)
        cand = self.table.index_select(0, (voxel[:, 0] * res + voxel[:, 1]) * res + voxel[:, 2])  # (n, M)
        flat = cand.clamp_min(0).reshape(-1)
        # Component-wise 1-D gathers and sums: far cheaper than gathering (n, M, 3) rows.
        d2 = sum(
            (self.positions_t[c].index_select(0, flat).view_as(cand) - points[:, c : c + 1]).pow_(2) for c in range(3)
        )
        d2 = d2.masked_fill_(cand < 0, float("inf"))
        pick = d2.topk(self.k, dim=-1, largest=False, sorted=True).indices
        idx = cand.gather(1, pick)
        outside = torch.nonzero(~inside).squeeze(-1)
        if outside.numel() > 0:
            idx[outside] = brute_force_nearest(points[outside], self.positions, self.k)
        return idx
