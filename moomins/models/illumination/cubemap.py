"""U_far: the far-field illumination, a learnable single-channel cubemap with a mip pyramid.

Reflection-based Spherical Voronoi shading (Sario et al. 2025, ``REFERENCES.md``) samples a
cubemap (6 faces, 256², initialised 0.25) along the reflected direction w_o at the mip level
``roughness * log2(face size)``, trilinearly between two mip levels. MooMIns keeps a single
intensity channel (Sec. 4.4, "Modifications to the Deferred Rendering").

Face convention (the OpenGL cubemap layout; everything is in the camera frame, x right,
y down, z forward). A direction d picks the face of its largest absolute coordinate (ties go to
the lower axis: x before y before z); ``face = 2 * axis + (d[axis] < 0)``, i.e. the order is
+X, -X, +Y, -Y, +Z, -Z. With m = |d[axis]| the face coordinates in [-1, 1] are

    face 0 (+X): u = -z/m, v = -y/m        face 1 (-X): u = +z/m, v = -y/m
    face 2 (+Y): u = +x/m, v = +z/m        face 3 (-Y): u = +x/m, v = -z/m
    face 4 (+Z): u = +x/m, v = -y/m        face 5 (-Z): u = -x/m, v = -y/m

u runs along a face's columns and v along its rows: texel (row i, column j) of an S×S face has
its centre at u = (2j + 1)/S - 1, v = (2i + 1)/S - 1 (``grid_sample``'s align_corners=False).

Seams: bilinear filtering is clamped at each face's border (``grid_sample``'s padding_mode=
"border"): a direction within half a texel of an edge reads the edge texels of its own face
rather than a blend with the neighbouring face. The seam is therefore continuous only up to the
difference of the two edge texels, which is what nvdiffrast's "cube" mode would smooth; at
256² (and 2 mip texels at the coarsest shared level) the difference is invisible after the
light has been learned, and every texel still receives its gradient.

Sampling is written as explicit gathers from a flattened pyramid instead of ``grid_sample``:
each pixel has its own face and its own pair of mip levels, which one ``grid_sample`` call
cannot express. It is exactly ``grid_sample(mode="bilinear", padding_mode="border",
align_corners=False)`` on the pixel's face and level (tested).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from moomins.errors import ConfigError

# Per face: the vectors whose dot product with d gives u * m and v * m (see the module docstring).
_U_AXES = ((0, 0, -1), (0, 0, 1), (1, 0, 0), (1, 0, 0), (1, 0, 0), (-1, 0, 0))
_V_AXES = ((0, -1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (0, -1, 0), (0, -1, 0))


def direction_to_face_uv(directions: Tensor) -> tuple[Tensor, Tensor]:
    """Map directions to cubemap faces and face coordinates.

    Args:
        directions: (n, 3), need not be normalised (must not be zero).

    Returns:
        face (n,) int64 in [0, 6) and uv (n, 2) in [-1, 1], in the convention of the module docstring.
        uv is differentiable w.r.t. the directions.
    """
    axis = directions.detach().abs().argmax(dim=-1)  # ties: the lower axis, as documented
    major = directions.gather(-1, axis[:, None]).squeeze(-1)
    face = 2 * axis + (major < 0).long()
    u_axes = directions.new_tensor(_U_AXES)[face]
    v_axes = directions.new_tensor(_V_AXES)[face]
    m = major.abs().clamp_min(1e-12)
    u = (u_axes * directions).sum(-1) / m
    v = (v_axes * directions).sum(-1) / m
    return face, torch.stack([u, v], dim=-1).clamp(-1.0, 1.0)


def face_uv_to_direction(face: Tensor, uv: Tensor) -> Tensor:
    """Inverse of :func:`direction_to_face_uv`: unit directions (n, 3) for faces (n,) and uv (n, 2)."""
    axis = torch.div(face, 2, rounding_mode="floor")
    sign = 1.0 - 2.0 * (face % 2).to(uv.dtype)
    major = F.one_hot(axis, 3).to(uv.dtype) * sign[:, None]
    u_axes = uv.new_tensor(_U_AXES)[face]
    v_axes = uv.new_tensor(_V_AXES)[face]
    # The three axis vectors of a face are orthonormal, so d = major + u * U + v * V.
    d = major + uv[:, :1] * u_axes + uv[:, 1:] * v_axes
    return F.normalize(d, dim=-1)


def texel_centre_directions(resolution: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Unit directions (6 * R * R, 3) through every texel centre, ordered (face, row, column)."""
    c = (2.0 * torch.arange(resolution, dtype=dtype, device=device) + 1.0) / resolution - 1.0
    v, u = torch.meshgrid(c, c, indexing="ij")
    uv = torch.stack([u, v], dim=-1).reshape(1, -1, 2).expand(6, -1, -1).reshape(-1, 2)
    face = torch.arange(6, device=device).repeat_interleave(resolution * resolution)
    return face_uv_to_direction(face, uv)


def texel_index(face: Tensor, uv: Tensor, resolution: int) -> Tensor:
    """Flat index (face * R + row) * R + column (n,) of the texel that contains each (face, uv)."""
    col = ((uv[:, 0] + 1.0) * 0.5 * resolution).floor().long().clamp(0, resolution - 1)
    row = ((uv[:, 1] + 1.0) * 0.5 * resolution).floor().long().clamp(0, resolution - 1)
    return (face * resolution + row) * resolution + col


def build_mip_pyramid(faces: Tensor) -> list[Tensor]:
    """Mip levels of a (6, S, S) cubemap by 2×2 average pooling, down to 1×1 (S a power of two)."""
    levels = [faces]
    while levels[-1].shape[-1] > 1:
        levels.append(F.avg_pool2d(levels[-1][:, None], 2)[:, 0])
    return levels


def _bilinear(flat: Tensor, offsets: Tensor, sizes: Tensor, level: Tensor, face: Tensor, uv: Tensor) -> Tensor:
    """Border-clamped bilinear lookup of (face, uv) at a per-sample mip level.

    flat holds every level's (6, S_l, S_l) texels one after the other; offsets (L,) and sizes (L,)
    locate level l. Returns (n,).
    """
    size = sizes[level]
    size_f = size.to(uv.dtype)
    # Continuous texel coordinates, texel centres at integers, clamped as padding_mode="border".
    x = ((uv[:, 0] + 1.0) * size_f - 1.0) * 0.5
    y = ((uv[:, 1] + 1.0) * size_f - 1.0) * 0.5
    x = torch.minimum(x.clamp_min(0.0), size_f - 1.0)
    y = torch.minimum(y.clamp_min(0.0), size_f - 1.0)
    x0 = x.detach().floor().long()
    y0 = y.detach().floor().long()
    x1 = torch.minimum(x0 + 1, size - 1)
    y1 = torch.minimum(y0 + 1, size - 1)
    fx = x - x0.to(uv.dtype)
    fy = y - y0.to(uv.dtype)
    base = offsets[level] + face * size * size

    def tap(row: Tensor, col: Tensor) -> Tensor:
        return flat[base + row * size + col]

    top = tap(y0, x0) * (1.0 - fx) + tap(y0, x1) * fx
    bottom = tap(y1, x0) * (1.0 - fx) + tap(y1, x1) * fx
    return top * (1.0 - fy) + bottom * fy


class FarField(nn.Module):
    """U_far: a learnable single-channel cubemap sampled with roughness-driven trilinear mip mapping.

    Args:
        face_size: S, texels per face side; a power of two (default 256, as SV).
        init_value: initial intensity of every texel (0.25, as SV).
    """

    def __init__(self, face_size: int = 256, init_value: float = 0.25) -> None:
        super().__init__()
        if face_size < 1 or face_size & (face_size - 1):
            raise ConfigError(f"illumination: cubemap face_size must be a power of two, got {face_size}")
        self.face_size = int(face_size)
        self.num_levels = int(math.log2(face_size)) + 1
        self.cubemap = nn.Parameter(torch.full((6, face_size, face_size), float(init_value)))

    def mip_level(self, roughness: Tensor) -> Tensor:
        """The continuous mip level roughness * log2(S) (n,), roughness clamped to [0, 1]."""
        return roughness.clamp(0.0, 1.0) * float(self.num_levels - 1)

    def forward(self, directions: Tensor, roughness: Tensor) -> Tensor:
        """c_far along unit directions (n, 3) for roughness (n, 1) in [0, 1]; returns (n, 1)."""
        levels = build_mip_pyramid(self.cubemap)
        flat = torch.cat([lvl.reshape(-1) for lvl in levels])
        sizes = torch.tensor([lvl.shape[-1] for lvl in levels], device=directions.device)
        offsets = torch.cumsum(6 * sizes * sizes, 0) - 6 * sizes * sizes
        face, uv = direction_to_face_uv(directions)
        level = self.mip_level(roughness.reshape(-1))
        lo = level.detach().floor().long().clamp(0, self.num_levels - 1)
        hi = (lo + 1).clamp(max=self.num_levels - 1)  # the last level blends with itself
        t = level - lo.to(level.dtype)
        c_lo = _bilinear(flat, offsets, sizes, lo, face, uv)
        c_hi = _bilinear(flat, offsets, sizes, hi, face, uv)
        return (c_lo + t * (c_hi - c_lo))[:, None]
