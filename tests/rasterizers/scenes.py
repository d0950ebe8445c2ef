"""Tiny random scenes for rasterizer tests, one family per hard case of the 2DGS definitions.

Every builder returns a :class:`~moomins.rasterizers.RasterInputs` (camera-frame surfels +
camera, ``scene.render(rasterize)`` runs a backend on it), float64 unless asked, deterministic in
``seed``. Shared with the compiled backend's tests: import the family you need
or iterate :data:`FAMILIES` (name -> builder).

    overlapping   many surfels piled on a few image points (ordering, weights, distortion)
    edge_on       surfels seen nearly edge-on: the low-pass term rho_2d wins (and exactly edge-on)
    near_plane    surfels behind or straddling the near plane, and one behind the camera
    off_screen    surfels whose footprint is partly (or wholly) outside the image
    one_tile_stop many opaque surfels inside one 4x4 tile: the T < 1e-4 stop is reached
    mixed         a bit of everything, with a background
    fronto_parallel(...)  one surfel facing the camera (closed-form footprint and depth)

Helpers: ``OUTPUT_KEYS``, ``output`` (RasterOutput or reference dict by name), ``loss_weights``
and ``weighted_loss`` (one scalar exercising every output), ``contributing_pairs`` (brute-force
per-pair alpha >= 1/255 and depth >= near mask), ``rel_err``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

import torch
from torch import Tensor

from moomins.geometry import matrix_to_quaternion
from moomins.rasterizers import RasterInputs


def intrinsics(width: int, height: int, focal: float) -> Tensor:
    """OpenCV K with a centred principal point ((W-1)/2, (H-1)/2)."""
    return torch.tensor([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0],
                         [0.0, 0.0, 1.0]], dtype=torch.float64)


def _unproject(px: Tensor, py: Tensor, z: Tensor, K: Tensor) -> Tensor:
    x = (px - K[0, 2]) / K[0, 0] * z
    y = (py - K[1, 2]) / K[1, 1] * z
    return torch.stack([x, y, z], -1)


def _random_quats(g: torch.Generator, n: int) -> Tensor:
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return q * (0.5 + torch.rand(n, 1, generator=g, dtype=torch.float64))  # not normalised


def quats_with_normal(normals: Tensor, g: torch.Generator) -> Tensor:
    """Quaternions whose third rotation column is ``normals`` (n,3), random spin about it."""
    n = normals / normals.norm(dim=-1, keepdim=True)
    helper = torch.randn(n.shape[0], 3, generator=g, dtype=torch.float64)
    t_u = torch.linalg.cross(n, helper, dim=-1)
    t_u = t_u / t_u.norm(dim=-1, keepdim=True)
    t_v = torch.linalg.cross(n, t_u, dim=-1)
    return matrix_to_quaternion(torch.stack([t_u, t_v, n], -1))


def _base(g: torch.Generator, n: int, width: int, height: int, focal: float, margin: float = 0.0,
          z_range: tuple[float, float] = (2.0, 4.0), px_sigma: tuple[float, float] = (0.6, 2.5),
          channels: int = 3) -> RasterInputs:
    K = intrinsics(width, height, focal)
    px = -margin + torch.rand(n, generator=g, dtype=torch.float64) * (width - 1 + 2 * margin)
    py = -margin + torch.rand(n, generator=g, dtype=torch.float64) * (height - 1 + 2 * margin)
    z = z_range[0] + torch.rand(n, generator=g, dtype=torch.float64) * (z_range[1] - z_range[0])
    sigma_px = px_sigma[0] + torch.rand(n, 2, generator=g, dtype=torch.float64) * (px_sigma[1] - px_sigma[0])
    return RasterInputs(
        means=_unproject(px, py, z, K),
        quats=_random_quats(g, n),
        scales=sigma_px * z[:, None] / focal,
        opacities=0.15 + 0.8 * torch.rand(n, generator=g, dtype=torch.float64),
        features=torch.rand(n, channels, generator=g, dtype=torch.float64),
        K=K, width=width, height=height,
    )


def overlapping(seed: int = 0, n: int = 24, width: int = 13, height: int = 11) -> RasterInputs:
    """Surfels piled onto three image points at different depths."""
    g = torch.Generator().manual_seed(seed)
    s = _base(g, n, width, height, focal=14.0)
    spots = torch.tensor([[4.0, 4.0], [8.5, 6.0], [6.0, 7.5]], dtype=torch.float64)
    pick = spots[torch.randint(0, 3, (n,), generator=g)] + 0.8 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    return replace(s, means=_unproject(pick[:, 0], pick[:, 1], s.means[:, 2], s.K))


def edge_on(seed: int = 0, n: int = 14, width: int = 12, height: int = 10) -> RasterInputs:
    """Normals nearly perpendicular to the viewing ray, and two exactly so.

    The exact ones use quaternions whose rotation matrices are exact in floating point
    ((1,1,1,1)/2 has normal (1,0,0); (1,-1,-1,-1)/2 has normal (0,1,0)) at centres with p_x = 0,
    resp. p_y = 0, so n . p = 0 exactly in every implementation (no flip: n . p <= 0 holds).
    """
    g = torch.Generator().manual_seed(seed)
    s = _base(g, n, width, height, focal=12.0, px_sigma=(1.0, 3.0))
    ray = s.means / s.means.norm(dim=-1, keepdim=True)
    side = torch.linalg.cross(ray, torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    side = side / side.norm(dim=-1, keepdim=True)
    tilt = 1e-3 * torch.randn(n, 1, generator=g, dtype=torch.float64)
    quats = quats_with_normal(side + tilt * ray, g)
    quats[0] = torch.tensor([0.5, 0.5, 0.5, 0.5], dtype=torch.float64)
    quats[1] = torch.tensor([0.5, -0.5, -0.5, -0.5], dtype=torch.float64)
    s.means[0, 0] = 0.0  # in place: _base's means are this scene's own tensor
    s.means[1, 1] = 0.0
    return replace(s, quats=quats)


def near_plane(seed: int = 0, n: int = 14, width: int = 12, height: int = 10) -> RasterInputs:
    """near = 1: some centres behind it, some in front with a footprint crossing it."""
    g = torch.Generator().manual_seed(seed)
    s = _base(g, n, width, height, focal=10.0, z_range=(0.6, 1.8), px_sigma=(1.0, 4.0))
    s.means[-1] = torch.tensor([0.1, -0.1, -1.0], dtype=torch.float64)  # behind the camera
    # Tilt some strongly so the ray-plane intersections spread in depth across the near plane.
    return replace(s, near=1.0, far=50.0, scales=s.scales * torch.tensor([2.5, 1.0], dtype=torch.float64))


def off_screen(seed: int = 0, n: int = 16, width: int = 11, height: int = 9) -> RasterInputs:
    """Centres up to a few pixels outside the image (footprints cut by the border)."""
    g = torch.Generator().manual_seed(seed)
    return _base(g, n, width, height, focal=11.0, margin=4.0, px_sigma=(0.8, 2.5))


def one_tile_stop(seed: int = 0, n: int = 40, width: int = 8, height: int = 8) -> RasterInputs:
    """Many opaque, broad surfels over one 4x4 tile: every pixel of it reaches T < 1e-4."""
    g = torch.Generator().manual_seed(seed)
    s = _base(g, n, width, height, focal=8.0, px_sigma=(2.0, 4.0))
    pick = 1.5 + torch.rand(n, 2, generator=g, dtype=torch.float64) * 2.0  # over pixels 0..3
    means = _unproject(pick[:, 0], pick[:, 1], s.means[:, 2], s.K)
    normals = -means / means.norm(dim=-1, keepdim=True) + 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    quats = quats_with_normal(normals, g)
    opacities = 0.6 + 0.39 * torch.rand(n, generator=g, dtype=torch.float64)
    opacities[:3] = 1.0  # alpha clamps at 0.99
    return replace(s, means=means, quats=quats, opacities=opacities)


def mixed(seed: int = 0, n: int = 30, width: int = 14, height: int = 10) -> RasterInputs:
    """A general scene with a background colour and a few low-opacity surfels."""
    g = torch.Generator().manual_seed(seed)
    s = _base(g, n, width, height, focal=12.0, margin=2.0, channels=2)
    s.opacities[:4] = torch.tensor([0.002, 0.01, 0.03, 1.0], dtype=torch.float64)
    return replace(s, background=torch.tensor([0.3, 0.7], dtype=torch.float64), near=0.5, far=20.0)


def fronto_parallel(width: int = 15, height: int = 13, focal: float = 10.0, depth: float = 2.0,
                    sigma: float = 0.4, opacity: float = 0.8,
                    offset: tuple[float, float] = (0.3, -0.2)) -> RasterInputs:
    """One surfel facing the camera (normal along -z); its footprint is known in closed form:
    alpha(x, y) = o exp(-|d|^2 / (2 (f s / z)^2)) where rho_3d <= rho_2d, d the pixel offset from
    the projected centre; its intersection depth is z everywhere."""
    K = intrinsics(width, height, focal)
    cx, cy = (width - 1) / 2.0 + offset[0], (height - 1) / 2.0 + offset[1]
    mean = _unproject(torch.tensor([cx], dtype=torch.float64), torch.tensor([cy], dtype=torch.float64),
                      torch.tensor([depth], dtype=torch.float64), K)
    return RasterInputs(
        means=mean, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
        scales=torch.tensor([[sigma, sigma]], dtype=torch.float64),
        opacities=torch.tensor([opacity], dtype=torch.float64),
        features=torch.tensor([[0.25, 0.5, 1.0]], dtype=torch.float64), K=K, width=width, height=height,
    )


FAMILIES: dict[str, Callable[..., RasterInputs]] = {
    "overlapping": overlapping,
    "edge_on": edge_on,
    "near_plane": near_plane,
    "off_screen": off_screen,
    "one_tile_stop": one_tile_stop,
    "mixed": mixed,
}


# --- helpers shared by the rasterizer tests -------------------------------------------------

OUTPUT_KEYS = ("features", "alpha", "normal", "depth", "median_depth", "distortion")


def output(out, key: str) -> Tensor:
    """An output of a backend (RasterOutput) or of ``dense_rasterize`` (dict) by name."""
    return out[key] if isinstance(out, dict) else getattr(out, key)


def loss_weights(scene: RasterInputs, seed: int = 0) -> dict[str, Tensor]:
    """Random per-pixel weights for every output, so one scalar loss exercises every backward
    path. The distortion weight is large (its values are tiny: NDC depths differ little)."""
    g = torch.Generator().manual_seed(1000 + seed)
    widths = {"features": scene.features.shape[1], "normal": 3}
    weights = {k: torch.randn(scene.height, scene.width, widths.get(k, 1), generator=g,
                              dtype=torch.float64) for k in OUTPUT_KEYS}
    weights["distortion"] = weights["distortion"] * 1e3
    return weights


def weighted_loss(out, weights: dict[str, Tensor]) -> Tensor:
    """sum over outputs of <output, weight>."""
    total = 0.0
    for key, w in weights.items():
        value = output(out, key)
        total = total + (value * w.to(device=value.device, dtype=value.dtype)).sum()
    return total  # type: ignore[return-value]


def contributing_pairs(scene: RasterInputs, apply_near: bool = True) -> Tensor:
    """(M, H, W) bool: pair (surfel, pixel) has alpha >= 1/255 and depth >= near (the contract's
    definitions, written out per surfel in float64, independent of any backend). With
    ``apply_near=False`` the per-pair near-plane test is left out (the centre test stays)."""
    from tests.rasterizers.dense_reference import _rotation

    s = scene.to(torch.float64)
    rot = _rotation(s.quats)
    ys, xs = torch.meshgrid(torch.arange(s.height, dtype=torch.float64),
                            torch.arange(s.width, dtype=torch.float64), indexing="ij")
    out = torch.zeros(s.n_surfels, s.height, s.width, dtype=torch.bool)
    for i in range(s.n_surfels):
        p = s.means[i]
        if not (s.near < float(p[2]) < s.far) or float(s.opacities[i]) <= 1 / 255:
            continue
        m = s.K @ torch.stack([s.scales[i, 0] * rot[i, :, 0], s.scales[i, 1] * rot[i, :, 1], p], 1)
        hu = xs[..., None] * m[2] - m[0]
        hv = ys[..., None] * m[2] - m[1]
        q = torch.linalg.cross(hu, hv, dim=-1)
        grazing = q[..., 0] ** 2 + q[..., 1] ** 2 >= 1e4 * q[..., 2] ** 2
        qz = torch.where(grazing, torch.ones_like(q[..., 2]), q[..., 2])
        u, v = q[..., 0] / qz, q[..., 1] / qz
        rho3 = torch.where(grazing, torch.full_like(u, float("inf")), u * u + v * v)
        c = m[:2, 2] / m[2, 2]
        rho2 = 2 * ((xs - c[0]) ** 2 + (ys - c[1]) ** 2)
        use3 = rho3 <= rho2
        depth = torch.where(use3, torch.where(grazing, m[2, 2], u * m[2, 0] + v * m[2, 1] + m[2, 2]), m[2, 2])
        alpha = (s.opacities[i] * torch.exp(-0.5 * torch.where(use3, rho3, rho2))).clamp_max(0.99)
        out[i] = (alpha >= 1 / 255) & ((depth >= s.near) | (not apply_near))
    return out


def rel_err(a: Tensor, b: Tensor) -> float:
    """max |a - b| / max(max |b|, tiny): the relative error the tests bound."""
    a, b = a.detach().to(torch.float64).cpu(), b.detach().to(torch.float64).cpu()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)) if b.numel() else 0.0
