"""Shared projection and the torch backend's tile binning against brute-force per-pair tests."""

from __future__ import annotations

import pytest
import torch

from moomins.geometry import quaternion_to_matrix
from moomins.rasterizers import RasterInputs
from moomins.rasterizers.base import ndc_from_pixels
from moomins.rasterizers.projection import project_surfels
from moomins.rasterizers.torch.binning import bin_surfels, repeat_index
from tests.rasterizers import scenes
from tests.rasterizers.dense_reference import _rotation
from tests.rasterizers.scenes import contributing_pairs

FAMILIES = sorted(scenes.FAMILIES)


def _project(scene: RasterInputs):
    return project_surfels(scene.means, scene.quats, scene.scales, scene.opacities, scene.K,
                           scene.width, scene.height, scene.near, scene.far)


@pytest.mark.parametrize("family", FAMILIES)
def test_footprint_boxes_and_visibility_cover_every_contributing_pair(family: str) -> None:
    scene = scenes.FAMILIES[family](2)
    proj = _project(scene)
    pairs = contributing_pairs(scene)
    assert bool(pairs.any())
    for i in range(scene.n_surfels):
        if not bool(pairs[i].any()):
            continue
        assert bool(proj.visible[i]), i
        ys, xs = torch.nonzero(pairs[i], as_tuple=True)
        x0, y0, x1, y1 = proj.bboxes[i].tolist()
        assert x0 <= int(xs.min()) and int(xs.max()) < x1 and y0 <= int(ys.min()) and int(ys.max()) < y1, i


@pytest.mark.parametrize("tile", [2, 4, 5])
@pytest.mark.parametrize("family", FAMILIES)
def test_tile_lists_hold_every_contributing_pair_in_compositing_order(family: str, tile: int) -> None:
    scene = scenes.FAMILIES[family](2)
    proj = _project(scene)
    bins = bin_surfels(proj, scene.width, scene.height, tile)
    pairs = contributing_pairs(scene)
    depth = scene.means[:, 2]
    for tid in range(bins.tiles_x * bins.tiles_y):
        lst = bins.surfel_ids[bins.offsets[tid]: bins.offsets[tid] + bins.counts[tid]].tolist()
        assert len(set(lst)) == len(lst)
        keys = [(float(depth[i]), i) for i in lst]
        assert keys == sorted(keys), "list not in ascending centre depth, ties by index"
        ty, tx = divmod(tid, bins.tiles_x)
        needed = pairs[:, ty * tile:(ty + 1) * tile, tx * tile:(tx + 1) * tile].flatten(1).any(1)
        missing = set(torch.nonzero(needed).squeeze(1).tolist()) - set(lst)
        assert not missing, (tid, missing)


def test_binning_is_tighter_than_the_box() -> None:
    """A round footprint skips the corner tiles of its box (rows are solved exactly)."""
    scene = scenes.fronto_parallel(width=40, height=40, focal=20.0, depth=2.0, sigma=0.7, opacity=1.0)
    proj = _project(scene)
    bins = bin_surfels(proj, scene.width, scene.height, 4)
    x0, y0, x1, y1 = proj.bboxes[0].tolist()
    box_tiles = ((x1 - 1) // 4 - x0 // 4 + 1) * ((y1 - 1) // 4 - y0 // 4 + 1)
    pairs = contributing_pairs(scene)[0]
    needed = pairs.reshape(10, 4, 10, 4).any(3).any(1).sum()
    assert int(needed) <= bins.n_entries < box_tiles


def test_repeat_index_matches_repeat_interleave() -> None:
    lengths = torch.tensor([0, 3, 0, 0, 1, 2, 0])
    expected = torch.repeat_interleave(torch.arange(lengths.shape[0]), lengths)
    assert torch.equal(repeat_index(lengths), expected)
    assert repeat_index(torch.zeros(3, dtype=torch.int64)).numel() == 0


def test_projection_conventions() -> None:
    scene = scenes.mixed(1)
    proj = _project(scene)
    centres = (scene.means @ scene.K.T)[:, :2] / scene.means[:, 2:3]
    assert torch.allclose(proj.centers, centres, rtol=0, atol=1e-12)
    assert torch.allclose(proj.means2d, ndc_from_pixels(centres, scene.width, scene.height), atol=1e-12)
    # The means2d shift is zero-valued: ray transforms are K [s_u t_u, s_v t_v, p] exactly.
    rot = _rotation(scene.quats)
    m = scene.K @ torch.stack([scene.scales[:, :1] * rot[:, :, 0], scene.scales[:, 1:] * rot[:, :, 1], scene.means], -1)
    assert torch.allclose(proj.ray_transforms, m, atol=1e-12)
    # Normals are unit, the third rotation column up to sign, and face the camera.
    assert torch.allclose(proj.normals.norm(dim=-1), torch.ones(scene.n_surfels, dtype=torch.float64))
    assert bool(((proj.normals * scene.means).sum(-1) <= 0).all())
    assert torch.allclose((proj.normals * rot[:, :, 2]).sum(-1).abs(), torch.ones(scene.n_surfels, dtype=torch.float64))
    # Order: ascending centre depth, ties by lower index.
    tied = scene.means.clone()
    tied[3, 2] = tied[7, 2]
    order = project_surfels(tied, scene.quats, scene.scales, scene.opacities, scene.K,
                            scene.width, scene.height, scene.near, scene.far).order.tolist()
    assert order.index(3) < order.index(7)
    assert [float(tied[i, 2]) for i in order] == sorted(float(z) for z in tied[:, 2])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projection_rotates_with_the_geometry_module_to_the_last_bit(dtype: torch.dtype) -> None:
    """The projection has no rotation formula of its own: its tangent axes and normals are
    ``moomins.geometry.quaternion_to_matrix``'s columns exactly, for quaternions of any norm."""
    g = torch.Generator().manual_seed(4)
    n = 400
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    quats = quats * torch.logspace(-3, 2, n, dtype=dtype)[:, None]  # norms over five decades
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([1.0, 1.0, 0.2], dtype=dtype)
    means[:, 2] += 4.0
    scales = 0.05 + 0.1 * torch.rand(n, 2, generator=g, dtype=dtype)
    opacities = torch.full((n,), 0.5, dtype=dtype)
    K = scenes.intrinsics(40, 30, 30.0).to(dtype)
    proj = project_surfels(means, quats, scales, opacities, K, 40, 30, 0.1, 100.0)
    rot = quaternion_to_matrix(quats)
    assert torch.equal(proj.ray_transforms[..., 0], (scales[:, :1] * rot[..., 0]) @ K.T)
    assert torch.equal(proj.ray_transforms[..., 1], (scales[:, 1:2] * rot[..., 1]) @ K.T)
    assert torch.equal(proj.normals.abs(), rot[..., 2].abs())
