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

Seams: before filtering, every face of every mip level is padded with a one-texel border read
from its neighbouring faces (the texel of the neighbour that contains the direction through the
border texel's centre). Bilinear filtering inside the padded face is then continuous across the
edges, also at the coarse levels where a texel covers a large part of a face (rough surfaces
read there; with a clamp, the 1×1 level would be a step function with six values). A padded
corner texel is the mean of the three texels meeting at that cube corner, which keeps the lookup
continuous along the edges right up to the corners (tested at every level).

Sampling is written as explicit gathers from a flattened padded pyramid instead of
``grid_sample``: each pixel has its own face and its own pair of mip levels, which one
``grid_sample`` call cannot express. Away from the face borders it is exactly
``grid_sample(mode="bilinear", align_corners=False)`` on the pixel's face and level (tested).
"""

from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=16)
def seam_padding_index(size: int) -> Tensor:
    """Indices (6, S+2, S+2, 3) into a flattened (6, S, S) level that pad each face from its neighbours.

    The padded texel is the mean of the three indexed texels. Interior entries repeat their own
    texel; an edge entry (row i, column j) repeats the texel whose face contains the direction
    through that border texel's centre (just beyond the edge); a corner entry holds the three
    texels that meet at that cube corner (its face's corner texel and the two edge neighbours).
    """
    c = (2.0 * torch.arange(-1, size + 1, dtype=torch.float64) + 1.0) / size - 1.0
    v, u = torch.meshgrid(c, c, indexing="ij")
    uv = torch.stack([u, v], dim=-1).reshape(1, -1, 2).expand(6, -1, -1).reshape(-1, 2)
    face = torch.arange(6).repeat_interleave((size + 2) ** 2)
    other_face, other_uv = direction_to_face_uv(face_uv_to_direction(face, uv))
    single = texel_index(other_face, other_uv, size).reshape(6, size + 2, size + 2)
    index = single[..., None].repeat(1, 1, 1, 3)
    last = size + 1
    for row, col, inner_row, inner_col in ((0, 0, 1, 1), (0, last, 1, size), (last, 0, size, 1), (last, last, size, size)):
        index[:, row, col] = torch.stack(
            [single[:, inner_row, inner_col], single[:, inner_row, col], single[:, row, inner_col]], dim=-1
        )
    return index


@functools.lru_cache(maxsize=16)
def _border_gathers(size: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`seam_padding_index` as the border of a padded level (its interior is the level itself):
    the flat padded positions of the edge texels and their sources, and the 24 corners and their
    three sources each."""
    index = seam_padding_index(size)
    padded = size + 2
    last = padded - 1
    face = torch.arange(6)[:, None]
    corner_rc = torch.tensor([0, last, last * padded, last * padded + last])[None, :]
    corners = (face * padded * padded + corner_rc).reshape(-1)
    edge = torch.ones(6, padded, padded, dtype=torch.bool)
    edge[:, 1:-1, 1:-1] = False
    edge.view(-1)[corners] = False
    edges = torch.nonzero(edge.reshape(-1)).squeeze(1)
    flat = index.reshape(-1, 3)
    return edges, flat[edges, 0].contiguous(), corners, flat[corners].contiguous()


def _level_sizes(face_size: int) -> list[int]:
    """The face sizes of the mip levels of a cubemap of ``face_size`` texels per side, down to 1."""
    return [face_size >> level for level in range(int(math.log2(face_size)) + 1)]


class _PaddedPyramid(torch.autograd.Function):
    """Every mip level of a (6, S, S) cubemap (2x2 means, :func:`build_mip_pyramid`), each padded from
    its neighbouring faces (:func:`seam_padding_index`), one after the other in one flat buffer.

    Written out with its adjoint because the padded pyramid is rebuilt on every shaded step: as
    gathers of every padded texel, autograd scattered each level's gradient back through an
    index_add over all of them; here the interior is a plain copy each way and only the border
    texels are gathered and scattered.
    """

    @staticmethod
    def forward(ctx, cubemap: Tensor) -> Tensor:  # type: ignore[override]
        levels = build_mip_pyramid(cubemap)
        sizes = [level.shape[-1] for level in levels]
        flat = cubemap.new_empty(sum(6 * (size + 2) ** 2 for size in sizes))
        start = 0
        for level, size in zip(levels, sizes):
            count = 6 * (size + 2) ** 2
            padded = flat[start:start + count]
            padded.view(6, size + 2, size + 2)[:, 1:-1, 1:-1] = level
            edges, sources, corners, corner_sources = (t.to(flat.device) for t in _border_gathers(size))
            texels = level.reshape(-1)
            padded[edges] = texels[sources]
            padded[corners] = texels[corner_sources.reshape(-1)].view(-1, 3).mean(-1)
            start += count
        ctx.sizes = sizes
        return flat

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        starts, start = [], 0
        for size in ctx.sizes:
            starts.append(start)
            start += 6 * (size + 2) ** 2
        coarser = None
        for size, start in reversed(list(zip(ctx.sizes, starts))):
            padded = grad[start:start + 6 * (size + 2) ** 2]
            level = padded.view(6, size + 2, size + 2)[:, 1:-1, 1:-1].clone()
            edges, sources, corners, corner_sources = (t.to(grad.device) for t in _border_gathers(size))
            texels = level.view(-1)
            texels.index_add_(0, sources, padded[edges])
            texels.index_add_(0, corner_sources.reshape(-1), (padded[corners] / 3.0).repeat_interleave(3))
            if coarser is not None:  # the 2x2 mean: each of the four texels gets a quarter
                level += 0.25 * coarser.repeat_interleave(2, dim=1).repeat_interleave(2, dim=2)
            coarser = level
        return coarser


def padded_pyramid(cubemap: Tensor) -> Tensor:
    """The seam-padded mip levels of ``cubemap`` (6, S, S) in one flat buffer (see :class:`_PaddedPyramid`)."""
    return _PaddedPyramid.apply(cubemap)


def _bilinear_taps(offsets: Tensor, sizes: Tensor, level: Tensor, face: Tensor,
                   uv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The four texels (4, n) of a bilinear lookup of (face, uv) at a per-sample mip level in the flat
    padded pyramid (offsets (L,) and unpadded sizes (L,) locate level l), and the weights fx, fy (n,)."""
    size = sizes[level]
    size_f = size.to(uv.dtype)
    padded = size + 2
    # Continuous texel coordinates in the padded face, texel centres at integers: u in [-1, 1]
    # spans [0.5, S + 0.5], so the four taps always lie inside the padded face.
    x = ((uv[:, 0] + 1.0) * size_f - 1.0) * 0.5 + 1.0
    y = ((uv[:, 1] + 1.0) * size_f - 1.0) * 0.5 + 1.0
    x0 = torch.minimum(x.detach().floor().long().clamp_min(0), size)
    y0 = torch.minimum(y.detach().floor().long().clamp_min(0), size)
    base = offsets[level] + face * padded * padded + y0 * padded + x0
    return torch.stack([base, base + 1, base + padded, base + padded + 1]), x - x0.to(uv.dtype), y - y0.to(uv.dtype)


def _lerp_taps(taps: Tensor, fx: Tensor, fy: Tensor) -> Tensor:
    """Bilinear interpolation (n,) of the four texel values (4, n) of :func:`_bilinear_taps`."""
    top = taps[0] + fx * (taps[1] - taps[0])
    bottom = taps[2] + fx * (taps[3] - taps[2])
    return top + fy * (bottom - top)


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
        # One flat buffer of every seam-padded level: a single gather serves any (face, level).
        flat = padded_pyramid(self.cubemap)
        sizes = torch.tensor(_level_sizes(self.face_size), device=self.cubemap.device)
        padded_texels = 6 * (sizes + 2) ** 2
        offsets = torch.cumsum(padded_texels, 0) - padded_texels
        face, uv = direction_to_face_uv(directions)
        level = self.mip_level(roughness.reshape(-1))
        lo = level.detach().floor().long().clamp(0, self.num_levels - 1)
        hi = (lo + 1).clamp(max=self.num_levels - 1)  # the last level blends with itself
        t = level - lo.to(level.dtype)
        index_lo, fx_lo, fy_lo = _bilinear_taps(offsets, sizes, lo, face, uv)
        index_hi, fx_hi, fy_hi = _bilinear_taps(offsets, sizes, hi, face, uv)
        # All eight texels in one gather: its backward is one scatter into the flat buffer.
        taps = flat.index_select(0, torch.cat([index_lo, index_hi]).reshape(-1)).view(8, -1)
        c_lo, c_hi = _lerp_taps(taps[:4], fx_lo, fy_lo), _lerp_taps(taps[4:], fx_hi, fy_hi)
        return (c_lo + t * (c_hi - c_lo))[:, None]
