"""U_near: the near-field illumination, V light probes each holding a soft spherical Voronoi map.

Reflection-based Spherical Voronoi shading (Sario et al. 2025, ``REFERENCES.md``): V probes sit at
fixed positions (MooMIns: drawn uniformly in the bounding box of G_multi, all placed instances,
Sec. 4.4 "Modifications to the Deferred Rendering"); each is a soft spherical Voronoi map (see
:mod:`~moomins.models.illumination.voronoi`) with learnable site directions and single-channel
colours, plus a learnable blend logit. A shaded point P (camera frame) blends its B = min(8, V)
nearest probes with Wendland weights

    w_b = (1 - q_b)^4 (4 q_b + 1),   q_b = d_b / d_B,   normalised to sum 1,

(d_B the distance of the B-th nearest probe, which therefore gets weight 0). Degenerate cases:
where the weights sum to (almost) zero, i.e. all B probes lie at the same distance d_B (always
so when B = 1, or when d_B = 0 because all coincide with P), the B probes get equal weights 1/B.
The same weights blend sigmoid(blend logit) into ā, the far/near mix of
:class:`~moomins.models.illumination.Illumination`.

The B nearest probes are found exactly with a voxel grid over the probes
(:mod:`~moomins.models.illumination.nearest`), rebuilt whenever the positions change.

The probe positions are buffers, not parameters (they are placed, then fixed: MooMIns optimises
object, poses and light, and the brief's learning rates name no probe-position group).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from moomins.errors import ConfigError
from moomins.geometry import fibonacci_sphere
from moomins.models.illumination.nearest import NearestProbeGrid
from moomins.models.illumination.voronoi import (
    KAPPA_TABLE,
    blended_soft_voronoi,
    build_site_lookup,
    cell_of_direction,
    kappa_from_roughness,
    unit_sites_component_major,
)

_WEIGHT_SUM_MIN = 1e-6  # below this the Wendland weights are degenerate (all q = 1)


def wendland_weights(distances: Tensor) -> Tensor:
    """Normalised Wendland C2 weights of (n, B) distances sorted ascending, q = d / d_B; returns (n, B).

    Rows whose weights sum below 1e-6 (all B distances equal, e.g. B = 1 or d_B = 0) get 1/B each.
    """
    d_last = distances[:, -1:]
    q = distances / d_last.clamp_min(1e-12)
    q = q.clamp(0.0, 1.0)
    w = (1.0 - q) ** 4 * (4.0 * q + 1.0)
    total = w.sum(dim=-1, keepdim=True)
    degenerate = total <= _WEIGHT_SUM_MIN
    uniform = torch.full_like(w, 1.0 / w.shape[-1])
    return torch.where(degenerate, uniform, w / total.clamp_min(_WEIGHT_SUM_MIN))


class NearField(nn.Module):
    """U_near: V light probes with soft spherical Voronoi maps and per-probe blend logits.

    Args:
        num_probes: V (default 128, as SV).
        num_sites: K sites per probe on a Fibonacci sphere (default 2048, as SV; the cost per pixel
            does not depend on K, only the lookup rebuild does).
        sites_per_cell: sites evaluated per pixel and probe (default 8, as SV).
        lookup_resolution: texels per cube face side of the nearest-site table (default 32, as SV).
        num_blend: nearest probes blended per pixel (default 8; min(8, V) are used).
        init_colour: initial site intensity (0.25, the far field's initial value, as SV).
        init_blend_logit: initial blend logit (0: ā = 0.5, as SV).
        refresh_every: in training mode, re-check the nearest-site table every this many forward
            calls (default 500, SV's interval); 0 disables (call :meth:`refresh_lookup` yourself).
        refresh_angle: a probe's table is rebuilt when one of its sites has turned by more than
            this many radians since the table was built (default 0.005, a tenth of a lookup texel).
        grid_resolution: voxels per axis of the exact nearest-probe search grid (default 32; see
            :mod:`~moomins.models.illumination.nearest`).
    """

    def __init__(
        self,
        num_probes: int = 128,
        num_sites: int = 2048,
        sites_per_cell: int = 8,
        lookup_resolution: int = 32,
        num_blend: int = 8,
        init_colour: float = 0.25,
        init_blend_logit: float = 0.0,
        refresh_every: int = 500,
        refresh_angle: float = 0.005,
        grid_resolution: int = 32,
    ) -> None:
        super().__init__()
        if num_probes < 1 or num_sites < 1 or sites_per_cell < 1 or num_blend < 1 or lookup_resolution < 1:
            raise ConfigError(
                "illumination: num_probes, num_sites, sites_per_cell, num_blend and lookup_resolution must be >= 1"
            )
        self.num_probes = int(num_probes)
        self.num_sites = int(num_sites)
        self.sites_per_cell = min(int(sites_per_cell), self.num_sites)
        self.lookup_resolution = int(lookup_resolution)
        self.num_blend = min(int(num_blend), self.num_probes)
        self.refresh_every = int(refresh_every)
        self.refresh_angle = float(refresh_angle)
        sites = fibonacci_sphere(num_sites, phase=0.0)[None].repeat(num_probes, 1, 1)
        # (V, K, 3) held component-major in memory (x of every site, then y, then z): shading
        # reads the coordinates as three planes, and transposing them costs more than the rest of
        # the sites' normalisation (measured); Adam and checkpoints see the same (V, K, 3) values.
        self.sites = nn.Parameter(sites.permute(2, 0, 1).contiguous().permute(1, 2, 0))
        self.colours = nn.Parameter(torch.full((num_probes, num_sites), float(init_colour)))
        self.blend_logits = nn.Parameter(torch.full((num_probes,), float(init_blend_logit)))
        self.register_buffer("positions", torch.rand(num_probes, 3) * 2.0 - 1.0)
        self.register_buffer("kappa_table", torch.tensor(KAPPA_TABLE))
        # The table (V, C, k) of candidate sites as indices into the flattened V * K sites (so a
        # pixel's gather needs no offset arithmetic), and the sites it was built from: derived
        # state, rebuilt lazily after loading.
        self.register_buffer("lookup", torch.empty(0, dtype=torch.int32), persistent=False)
        self.register_buffer("_sites_at_build", torch.empty(0), persistent=False)
        self._calls_since_refresh = 0
        self.grid_resolution = int(grid_resolution)
        self._grid: Optional[NearestProbeGrid] = None

    def reset_positions(self, box_min: Tensor, box_max: Tensor, generator: Optional[torch.Generator] = None) -> None:
        """Place the probes uniformly at random in the axis-aligned box [box_min, box_max] (3,) each.

        MooMIns calls this with the bounding box of G_multi (all placed instances), not of the
        canonical object.
        """
        lo = torch.as_tensor(box_min, dtype=self.positions.dtype, device=self.positions.device).reshape(3)
        hi = torch.as_tensor(box_max, dtype=self.positions.dtype, device=self.positions.device).reshape(3)
        if bool((hi < lo).any()):
            raise ConfigError(f"illumination: probe box has box_max < box_min ({hi.tolist()} < {lo.tolist()})")
        u = torch.rand(self.num_probes, 3, generator=generator, dtype=self.positions.dtype,
                       device=generator.device if generator is not None else self.positions.device)
        self.positions.copy_(lo + u.to(lo.device) * (hi - lo))

    def unit_sites(self) -> Tensor:
        """The site directions normalised to the unit sphere (V, K, 3), exactly as shading reads them."""
        return unit_sites_component_major(self.sites).T.reshape(self.sites.shape)

    @torch.no_grad()
    def refresh_lookup(self, force: bool = False) -> int:
        """Rebuild the nearest-site table of every probe whose sites moved more than ``refresh_angle``.

        With ``force`` (or no table yet) every probe is rebuilt. Probes whose sites are identical to
        the previous probe's (the Fibonacci initialisation) share its table instead of recomputing it.
        Returns the number of probes rebuilt.
        """
        sites = self.unit_sites().detach()
        cells = 6 * self.lookup_resolution**2
        fresh = self.lookup.numel() == 0 or tuple(self.lookup.shape) != (self.num_probes, cells, self.sites_per_cell)
        if force or fresh or self._sites_at_build.shape != sites.shape:
            todo = torch.ones(self.num_probes, dtype=torch.bool, device=sites.device)
            self.lookup = torch.empty(
                self.num_probes, cells, self.sites_per_cell, dtype=torch.int32, device=sites.device
            )
        else:
            cos_moved = (sites * self._sites_at_build).sum(-1).amin(dim=-1)
            todo = cos_moved < torch.cos(torch.tensor(self.refresh_angle, dtype=sites.dtype))
        rebuilt = 0
        previous: Optional[int] = None
        for v in torch.nonzero(todo).flatten().tolist():
            if previous is not None and torch.equal(sites[v], sites[previous]):
                self.lookup[v] = self.lookup[previous] + (v - previous) * self.num_sites
            else:
                local = build_site_lookup(sites[v : v + 1], self.lookup_resolution, self.sites_per_cell)[0]
                self.lookup[v] = local + v * self.num_sites
                rebuilt += 1
            previous = v
        self._sites_at_build = sites.clone()
        self._calls_since_refresh = 0
        return rebuilt

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        # Loaded sites invalidate the table; it is rebuilt on the next forward.
        self.lookup = torch.empty(0, dtype=torch.int32, device=self.sites.device)

    def _maybe_refresh(self) -> None:
        if self.lookup.numel() == 0:
            self.refresh_lookup(force=True)
        elif self.training and self.refresh_every > 0:
            self._calls_since_refresh += 1
            if self._calls_since_refresh >= self.refresh_every:
                self.refresh_lookup()

    def nearest_probes(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """The B nearest probes of points (n, 3): indices (B, n) and Wendland weights (B, n).

        Results are laid out probe-major ((B, n), pixels innermost) because every later operation
        reduces over the small leading axes, which is several times faster on a CPU than reducing
        a trailing axis of length 8.
        """
        positions = self.positions.to(points.dtype)
        with torch.no_grad():
            grid = self._grid
            if grid is None or not grid.matches(positions):
                # (Re)built whenever the probes were placed anew, loaded or converted.
                grid = self._grid = NearestProbeGrid(positions, self.num_blend, self.grid_resolution)
            idx = grid(points).T.contiguous()
        diff = points.T[:, None, :] - positions.T[:, idx]  # (3, B, n)
        # sqrt of a clamped square: differentiable, and no inf gradient where a probe sits on P.
        dist = diff.pow(2).sum(0).clamp_min(1e-24).sqrt()
        return idx, wendland_weights(dist.T).T

    def forward(self, points: Tensor, directions: Tensor, roughness: Tensor) -> tuple[Tensor, Tensor]:
        """c_near and ā at camera-frame points (n, 3) along unit directions (n, 3), roughness (n, 1).

        Returns:
            c_near (n, 1) and a_bar (n, 1) = sum_b w_b sigmoid(blend_logit_b).
        """
        self._maybe_refresh()
        n = points.shape[0]
        k = self.sites_per_cell
        idx, weights = self.nearest_probes(points)  # (B, n)
        # index_select, not advanced indexing: the backward of ``x[idx]`` with repeated indices
        # is an index_put_ with accumulate, which torch runs on CPU with atomic float adds in
        # parallel, so its sums depend on thread timing (seen: runs of one seed differing under
        # load). index_select's backward (index_add_) sums in a fixed order.
        blend = torch.sigmoid(self.blend_logits).index_select(0, idx.reshape(-1)).view_as(idx)
        a_bar = (weights * blend).sum(0)
        # The B-th probe has Wendland weight exactly 0 (q = 1, and dw/dq = 0 there), so it adds
        # neither value nor gradient: evaluate only the first B - 1 (all B in the degenerate
        # equal-weight case, which needs them and is rare).
        used = self.num_blend
        if used > 1 and not bool((weights[-1] > 0).any()):
            used -= 1
        idx, weights = idx[:used], weights[:used]
        cell = cell_of_direction(directions, self.lookup_resolution)  # (n,)
        # Candidate sites (k, E, n) as int32 indices into the V * K sites, read from the (V, C, k) table.
        row = (idx * self.lookup.shape[1] + cell[None, :]) * k
        slot = torch.arange(k, device=idx.device)[:, None, None]
        flat = self.lookup.reshape(-1).index_select(0, (row[None] + slot).reshape(-1)).view(k, used, n)
        kappa = kappa_from_roughness(roughness.reshape(-1), self.kappa_table.to(directions.dtype))
        c_near = blended_soft_voronoi(unit_sites_component_major(self.sites), self.colours.reshape(-1), flat,
                                      directions.T.contiguous(), kappa, weights)
        return c_near[:, None], a_bar[:, None]
