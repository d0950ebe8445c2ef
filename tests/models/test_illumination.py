"""U_far (cubemap), U_near (spherical Voronoi probes) and their combination."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from moomins.errors import ConfigError
from moomins.models.illumination import DEFAULT_LEARNING_RATES, FarField, Illumination, NearField
from moomins.models.illumination.cubemap import (
    build_mip_pyramid,
    direction_to_face_uv,
    face_uv_to_direction,
    padded_pyramid,
    seam_padding_index,
    texel_centre_directions,
)
from moomins.geometry import fibonacci_sphere
from moomins.models.illumination.nearest import NearestProbeGrid, brute_force_nearest
from moomins.models.illumination.probes import wendland_weights
from moomins.models.illumination.voronoi import (
    KAPPA_TABLE,
    build_site_lookup,
    cell_of_direction,
    kappa_from_roughness,
    soft_voronoi_all_sites,
    blended_soft_voronoi,
    unit_sites_component_major,
)


def random_dirs(n: int, dtype=torch.float32) -> torch.Tensor:
    return F.normalize(torch.randn(n, 3, dtype=dtype), dim=-1)


# ----------------------------------------------------------------------------- cubemap


def test_face_mapping_matches_brute_force_argmax_rule() -> None:
    d = torch.randn(5000, 3) * torch.rand(5000, 1) * 10
    face, uv = direction_to_face_uv(d)
    expected = []
    for x in d.tolist():
        axis = max(range(3), key=lambda a: abs(x[a]))
        expected.append(2 * axis + (1 if x[axis] < 0 else 0))
    assert face.tolist() == expected
    assert bool((uv.abs() <= 1).all())
    # The convention of the module docstring, checked coordinate by coordinate on face +Z and -X.
    fz = face == 4
    m = d[fz, 2].abs()
    torch.testing.assert_close(uv[fz, 0], d[fz, 0] / m)
    torch.testing.assert_close(uv[fz, 1], -d[fz, 1] / m)
    fx = face == 1
    m = d[fx, 0].abs()
    torch.testing.assert_close(uv[fx, 0], d[fx, 2] / m)
    torch.testing.assert_close(uv[fx, 1], -d[fx, 1] / m)


def test_face_uv_round_trip() -> None:
    d = random_dirs(2000, torch.float64)
    face, uv = direction_to_face_uv(d)
    torch.testing.assert_close(face_uv_to_direction(face, uv), d)


def test_faces_holding_their_index_return_it_along_the_axes() -> None:
    far = FarField(face_size=16)
    with torch.no_grad():
        far.cubemap.copy_(torch.arange(6.0)[:, None, None].expand(6, 16, 16))
    axes = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    for r in (0.0, 0.3, 1.0):
        out = far(axes, torch.full((6, 1), r))
        torch.testing.assert_close(out[:, 0], torch.arange(6.0))


def test_level_zero_returns_texel_values_at_texel_centres() -> None:
    far = FarField(face_size=8)
    with torch.no_grad():
        far.cubemap.uniform_(0, 1)
    dirs = texel_centre_directions(8)
    out = far(dirs, torch.zeros(dirs.shape[0], 1))
    torch.testing.assert_close(out[:, 0], far.cubemap.detach().reshape(-1))


def test_constant_cubemap_is_constant_at_every_roughness() -> None:
    far = FarField(face_size=32, init_value=0.25)
    dirs = random_dirs(3000)
    rough = torch.rand(3000, 1)
    rough[:10] = 1.0  # the last pyramid level exactly
    rough[10:20] = 0.0
    torch.testing.assert_close(far(dirs, rough), torch.full((3000, 1), 0.25))


@pytest.mark.parametrize("level", [0, 1, 3])
def test_sampling_equals_grid_sample_away_from_the_seams(level: int) -> None:
    size = 16
    far = FarField(face_size=size)
    with torch.no_grad():
        far.cubemap.uniform_(0, 1)
    face_id = 4
    inner = 1.0 - 1.0 / (size >> level)  # the outermost texel centres
    uv = (torch.rand(500, 2) * 2 - 1) * inner
    dirs = face_uv_to_direction(torch.full((500,), face_id), uv)
    rough = torch.full((500, 1), level / math.log2(size))
    out = far(dirs, rough)[:, 0]
    tex = build_mip_pyramid(far.cubemap.detach())[level][face_id]
    ref = F.grid_sample(tex[None, None], uv[None, None], mode="bilinear", align_corners=False)
    torch.testing.assert_close(out, ref.reshape(-1), atol=1e-5, rtol=1e-5)


def test_seam_padding_reads_the_neighbouring_face() -> None:
    size = 4
    index = seam_padding_index(size)
    own = torch.arange(6 * size * size).reshape(6, size, size)
    assert torch.equal(index[:, 1:-1, 1:-1], own[..., None].expand(6, size, size, 3))
    # +Z's right neighbour (u > 1, i.e. +x) is +X's left column (u' = -z/x -> -1), rows aligned.
    assert torch.equal(index[4, 1:-1, -1, 0], own[0, :, 0])
    # +X's left neighbour (u < -1, towards +z) is +Z's right column.
    assert torch.equal(index[0, 1:-1, 0, 0], own[4, :, -1])
    # A corner holds the three texels meeting at the cube corner, one from each face.
    corner = index[4, 0, -1]
    assert sorted((corner // (size * size)).tolist()) == sorted({4, 0, int(index[4, 0, 1, 0]) // (size * size)})


EDGES = {
    "+X/+Z": (lambda v, e: torch.stack([1 + e + 0 * v, v, 1 + 0 * v], -1),
              lambda v, e: torch.stack([1 + 0 * v, v, 1 + e + 0 * v], -1)),
    "+Z/-Y": (lambda v, e: torch.stack([v, -1 + 0 * v, 1 + e + 0 * v], -1),
              lambda v, e: torch.stack([v, -1 - e + 0 * v, 1 + 0 * v], -1)),
}


@pytest.mark.parametrize("edge", sorted(EDGES))
@pytest.mark.parametrize("level", [0, 2, 3, 4])
def test_lookup_is_continuous_across_a_seam(level: int, edge: str) -> None:
    far = FarField(face_size=16)
    with torch.no_grad():
        far.cubemap.uniform_(0, 1)
    v = torch.rand(500) * 1.98 - 0.99  # along the whole edge, corners included
    side_a, side_b = (f(v, 1e-5) for f in EDGES[edge])
    assert len(set(direction_to_face_uv(side_a)[0].tolist())) == 1
    assert set(direction_to_face_uv(side_a)[0].tolist()) != set(direction_to_face_uv(side_b)[0].tolist())
    rough = torch.full((500, 1), level / 4.0)
    with torch.no_grad():
        jump = (far(F.normalize(side_a, dim=-1), rough) - far(F.normalize(side_b, dim=-1), rough)).abs()
    assert float(jump.max()) < 1e-3


def test_mip_levels_are_lerped() -> None:
    far = FarField(face_size=16)
    with torch.no_grad():
        far.cubemap.uniform_(0, 1)
    dirs = random_dirs(200)
    lvl = lambda x: torch.full((200, 1), x / 4.0)  # noqa: E731 (log2 16 = 4 levels above 0)
    mid = far(dirs, lvl(1.25))
    torch.testing.assert_close(mid, 0.75 * far(dirs, lvl(1.0)) + 0.25 * far(dirs, lvl(2.0)))


def test_gradients_reach_cubemap_texels() -> None:
    far = FarField(face_size=8)
    dirs = random_dirs(50)
    far(dirs, torch.rand(50, 1)).sum().backward()
    grad = far.cubemap.grad
    # The filter weights of each sample sum to one, through the pyramid as well.
    torch.testing.assert_close(grad.sum(), torch.tensor(50.0))
    assert int((grad > 0).sum()) > 20


def test_far_field_gradcheck_float64() -> None:
    far = FarField(face_size=8).double()
    with torch.no_grad():
        far.cubemap.uniform_(0, 1)
    dirs = random_dirs(6, torch.float64).requires_grad_(True)
    rough = (torch.rand(6, 1, dtype=torch.float64) * 0.9 + 0.05).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d, r: far(d, r), (dirs, rough))


def test_padded_pyramid_is_every_level_seam_padded_and_gradchecks() -> None:
    cubemap = torch.rand(6, 8, 8, dtype=torch.float64, requires_grad=True)
    flat = padded_pyramid(cubemap)
    start = 0
    for level in build_mip_pyramid(cubemap.detach()):
        size = level.shape[-1]
        padded = flat[start:start + 6 * (size + 2) ** 2].view(6, size + 2, size + 2)
        # every padded texel is the mean of the three texels seam_padding_index names
        expected = level.reshape(-1)[seam_padding_index(size)].mean(-1)
        torch.testing.assert_close(padded, expected)
        start += padded.numel()
    assert start == flat.numel()
    assert torch.autograd.gradcheck(padded_pyramid, (cubemap,))


def test_face_size_must_be_a_power_of_two() -> None:
    with pytest.raises(ConfigError):
        FarField(face_size=48)


# ----------------------------------------------------------------------------- spherical Voronoi


def test_kappa_table_interpolation() -> None:
    table = torch.tensor(KAPPA_TABLE)
    r = torch.arange(10.0) / 9.0
    torch.testing.assert_close(kappa_from_roughness(r, table), table)
    torch.testing.assert_close(kappa_from_roughness(torch.tensor([1 / 18]), table), torch.tensor([1200.0]))
    torch.testing.assert_close(kappa_from_roughness(torch.tensor([-1.0, 2.0]), table), torch.tensor([1500.0, 0.0]))


def test_fibonacci_sphere_is_unit_and_balanced() -> None:
    pts = fibonacci_sphere(2048, phase=0.0)
    torch.testing.assert_close(pts.norm(dim=-1), torch.ones(2048))
    assert float(pts.mean(0).abs().max()) < 1e-3


def test_lookup_table_holds_nearest_sites_sorted() -> None:
    sites = fibonacci_sphere(100, phase=0.0)[None]
    table = build_site_lookup(sites, resolution=4, sites_per_cell=5)
    centres = texel_centre_directions(4)
    ref = (centres @ sites[0].T).topk(5, dim=-1).indices
    assert torch.equal(table[0].long(), ref)


def single_probe(num_sites: int = 2048, sites_per_cell: int = 8, **kw) -> NearField:
    near = NearField(num_probes=1, num_sites=num_sites, sites_per_cell=sites_per_cell, **kw)
    with torch.no_grad():
        near.colours.uniform_(0, 1)
    return near


def test_infinite_kappa_gives_the_nearest_sites_colour() -> None:
    # float64 and kappa = 1e9: the softmax is an argmax unless two sites tie to ~1e-8 in <s, w>.
    near = single_probe().double()
    near.kappa_table.fill_(1e9)
    dirs = random_dirs(2000, torch.float64)
    c, _ = near(torch.zeros(2000, 3, dtype=torch.float64), dirs, torch.rand(2000, 1, dtype=torch.float64))
    nearest = (dirs @ near.unit_sites()[0].T).argmax(dim=-1)
    torch.testing.assert_close(c[:, 0], near.colours.detach()[0, nearest])


@pytest.mark.parametrize(
    "sites_per_cell, roughness, max_err, mean_err",
    [(8, 0.0, 0.01, 1e-4), (8, 1 / 9, 0.05, 2e-3), (16, 0.0, 1e-5, 1e-6), (16, 1 / 9, 1e-3, 1e-5)],
)
def test_lookup_matches_all_sites_softmax_at_high_kappa(sites_per_cell, roughness, max_err, mean_err) -> None:
    near = single_probe(sites_per_cell=sites_per_cell)
    n = 20000
    dirs = random_dirs(n)
    rough = torch.full((n, 1), roughness)
    with torch.no_grad():
        c, _ = near(torch.zeros(n, 3), dirs, rough)
        kappa = kappa_from_roughness(rough[:, 0], near.kappa_table)
        ref = soft_voronoi_all_sites(dirs, near.unit_sites()[0], near.colours[0], kappa)
    err = (c[:, 0] - ref).abs()
    assert float(err.max()) < max_err
    assert float(err.mean()) < mean_err


def test_blended_soft_voronoi_matches_autograd_reference_and_gradchecks() -> None:
    torch.manual_seed(1)
    m, k, b, n = 30, 4, 3, 5
    sites = F.normalize(torch.randn(m, 3, dtype=torch.float64), dim=-1).T.contiguous().requires_grad_(True)
    colours = torch.rand(m, dtype=torch.float64, requires_grad=True)
    flat = torch.randint(0, m, (k, b, n))
    dirs = F.normalize(torch.randn(n, 3, dtype=torch.float64), dim=-1).T.contiguous().requires_grad_(True)
    kappa = (torch.rand(n, dtype=torch.float64) * 20).requires_grad_(True)
    weights = torch.rand(b, n, dtype=torch.float64, requires_grad=True)
    out = blended_soft_voronoi(sites, colours, flat, dirs, kappa, weights)
    s = sites.T[flat]  # (k, b, n, 3)
    logits = kappa * (s * dirs.T).sum(-1)
    ref = (weights * (torch.softmax(logits, dim=0) * colours[flat]).sum(0)).sum(0)
    torch.testing.assert_close(out, ref)
    upstream = torch.rand(n, dtype=torch.float64)
    mine = torch.autograd.grad(out, (sites, colours, dirs, kappa, weights), upstream)
    expected = torch.autograd.grad(ref, (sites, colours, dirs, kappa, weights), upstream)
    for a, e in zip(mine, expected):
        torch.testing.assert_close(a, e)
    assert torch.autograd.gradcheck(blended_soft_voronoi, (sites, colours, flat, dirs, kappa, weights))


def test_unit_sites_are_f_normalize_component_major_and_gradcheck() -> None:
    torch.manual_seed(3)
    sites = torch.randn(4, 7, 3, dtype=torch.float64, requires_grad=True)
    unit = unit_sites_component_major(sites)
    reference = F.normalize(sites, dim=-1).reshape(-1, 3).T
    torch.testing.assert_close(unit, reference)
    upstream = torch.rand(3, 28, dtype=torch.float64)
    torch.testing.assert_close(torch.autograd.grad(unit, sites, upstream)[0],
                               torch.autograd.grad(reference, sites, upstream)[0])
    assert torch.autograd.gradcheck(unit_sites_component_major, (sites,))
    single = torch.randn(2, 5, 3)
    torch.testing.assert_close(unit_sites_component_major(single), F.normalize(single, dim=-1).reshape(-1, 3).T)


# ----------------------------------------------------------------------------- probe blending


def test_wendland_weights_sum_to_one_and_vanish_at_the_last_neighbour() -> None:
    d = torch.rand(100, 8).sort(dim=-1).values + 0.01
    w = wendland_weights(d)
    torch.testing.assert_close(w.sum(-1), torch.ones(100))
    assert bool((w[:, -1] == 0).all())
    assert bool((w[:, :-1] > 0).all())
    # Closer probes weigh more.
    assert bool((w[:, :-1].diff(dim=-1) <= 1e-7).all())


def test_wendland_weights_degenerate_cases() -> None:
    torch.testing.assert_close(wendland_weights(torch.tensor([[2.0]])), torch.tensor([[1.0]]))  # V = 1
    torch.testing.assert_close(wendland_weights(torch.zeros(1, 8)), torch.full((1, 8), 1 / 8))  # d_8 = 0
    torch.testing.assert_close(wendland_weights(torch.full((1, 3), 0.5)), torch.full((1, 3), 1 / 3))  # equidistant


def test_nearest_probes_and_fewer_probes_than_eight() -> None:
    near = NearField(num_probes=20, num_sites=64)
    near.reset_positions(torch.zeros(3), torch.ones(3), torch.Generator().manual_seed(3))
    pts = torch.rand(50, 3)
    idx, w = near.nearest_probes(pts)
    ref = torch.cdist(pts, near.positions).argsort(dim=-1)[:, :8]
    assert torch.equal(idx.T, ref)
    torch.testing.assert_close(w.sum(0), torch.ones(50))
    few = NearField(num_probes=3, num_sites=64)
    idx, w = few.nearest_probes(pts)
    assert idx.shape == (3, 50)
    torch.testing.assert_close(w.sum(0), torch.ones(50))


def test_reset_positions_fills_the_box_reproducibly() -> None:
    near = NearField(num_probes=500, num_sites=16)
    lo, hi = torch.tensor([-1.0, 0.0, 2.0]), torch.tensor([1.0, 0.5, 6.0])
    near.reset_positions(lo, hi, torch.Generator().manual_seed(0))
    first = near.positions.clone()
    assert bool(((first >= lo) & (first <= hi)).all())
    torch.testing.assert_close(first.amin(0), lo, atol=0.05, rtol=0)
    torch.testing.assert_close(first.amax(0), hi, atol=0.05, rtol=0)
    near.reset_positions(lo, hi, torch.Generator().manual_seed(0))
    assert torch.equal(near.positions, first)
    with pytest.raises(ConfigError):
        near.reset_positions(hi, lo)


def test_lookup_refresh_rebuilds_only_moved_probes_and_every_n_calls() -> None:
    near = NearField(num_probes=4, num_sites=256, lookup_resolution=8, refresh_every=3)

    def fresh() -> torch.Tensor:  # the table from scratch, as indices into the flattened V * K sites
        local = build_site_lookup(near.unit_sites().detach(), 8, near.sites_per_cell)
        return local + (torch.arange(4, dtype=torch.int32) * 256)[:, None, None]

    assert near.refresh_lookup(force=True) == 1  # identical Fibonacci sites share one build
    assert torch.equal(near.lookup, fresh())
    with torch.no_grad():
        near.sites[2].copy_(F.normalize(torch.randn(256, 3), dim=-1))
    assert near.refresh_lookup() == 1
    assert torch.equal(near.lookup, fresh())
    # Automatic refresh in training mode, every refresh_every calls.
    with torch.no_grad():
        near.sites[1].copy_(F.normalize(torch.randn(256, 3), dim=-1))
    near.train()
    args = (torch.rand(5, 3), random_dirs(5), torch.rand(5, 1))
    near(*args)
    near(*args)
    assert not torch.equal(near.lookup, fresh())
    near(*args)
    assert torch.equal(near.lookup, fresh())


def test_near_field_gradcheck_float64() -> None:
    torch.manual_seed(2)
    near = NearField(num_probes=5, num_sites=12, sites_per_cell=4, num_blend=4, lookup_resolution=2, refresh_every=0)
    near = near.double()
    near.reset_positions(torch.zeros(3), torch.ones(3), torch.Generator().manual_seed(1))
    with torch.no_grad():
        near.colours.uniform_(0, 1)
        near.blend_logits.normal_()
    near.refresh_lookup(force=True)
    pts = torch.rand(3, 3, dtype=torch.float64, requires_grad=True)
    dirs = random_dirs(3, torch.float64).requires_grad_(True)
    rough = (torch.rand(3, 1, dtype=torch.float64) * 0.3 + 0.6).requires_grad_(True)  # soft: all sites matter
    params = (near.sites, near.colours, near.blend_logits)

    def f(p, d, r, *_):
        c, a = near(p, d, r)
        return torch.cat([c, a], dim=-1)

    # The discrete choices (nearest probes, lookup texel) are fixed under the tiny perturbations.
    assert torch.autograd.gradcheck(f, (pts, dirs, rough, *params))


# ----------------------------------------------------------------------------- combination


def tiny_illumination(**kw) -> Illumination:
    illum = Illumination(far={"face_size": 8}, near={"num_probes": 6, "num_sites": 64, "lookup_resolution": 4}, **kw)
    illum.reset_probe_positions(torch.zeros(3), torch.ones(3), torch.Generator().manual_seed(0))
    with torch.no_grad():
        if illum.far is not None:
            illum.far.cubemap.uniform_(0, 1)
        if illum.near is not None:
            illum.near.colours.uniform_(0, 1)
            illum.near.blend_logits.normal_()
    return illum


def test_specular_blends_far_and_near() -> None:
    illum = tiny_illumination()
    pts, dirs, rough = torch.rand(30, 3), random_dirs(30), torch.rand(30, 1)
    c_far = illum.far(dirs, rough)
    c_near, a_bar = illum.near(pts, dirs, rough)
    torch.testing.assert_close(illum.specular(pts, dirs, rough), a_bar * c_far + (1 - a_bar) * c_near)
    assert bool(((a_bar > 0) & (a_bar < 1)).all())


def test_ablation_switches() -> None:
    pts, dirs, rough = torch.rand(30, 3), random_dirs(30), torch.rand(30, 1)
    only_far = tiny_illumination(use_near=False)
    torch.testing.assert_close(only_far.specular(pts, dirs, rough), only_far.far(dirs, rough))
    only_near = tiny_illumination(use_far=False)
    torch.testing.assert_close(only_near.specular(pts, dirs, rough), only_near.near(pts, dirs, rough)[0])
    none = Illumination(use_far=False, use_near=False)
    assert torch.equal(none.specular(pts, dirs, rough), torch.zeros(30, 1))
    assert none.param_groups() == [] and list(none.parameters()) == []
    assert [g["name"] for g in only_far.param_groups()] == ["cubemap"]
    assert [g["name"] for g in only_near.param_groups()] == ["probe_sites", "probe_colours"]


def test_param_groups_and_gradients_reach_every_light_parameter() -> None:
    illum = tiny_illumination()
    groups = illum.param_groups()
    assert {g["name"]: g["lr"] for g in groups} == DEFAULT_LEARNING_RATES
    assert DEFAULT_LEARNING_RATES == {"cubemap": 2e-3, "probe_sites": 2e-3, "probe_colours": 1.5e-4, "probe_blend": 1e-3}
    grouped = {id(p) for g in groups for p in g["params"]}
    assert grouped == {id(p) for p in illum.parameters()}
    pts, dirs, rough = torch.rand(40, 3), random_dirs(40), torch.rand(40, 1) * 0.5
    illum.specular(pts, dirs, rough).pow(2).sum().backward()
    for g in groups:
        for p in g["params"]:
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, g["name"]
    assert Illumination(lr={"cubemap": 1.0}).param_groups()[0]["lr"] == 1.0


def test_a_single_probe_is_used_alone() -> None:
    near = single_probe(num_sites=64, lookup_resolution=4)
    near.kappa_table.fill_(50.0)
    dirs = random_dirs(100)
    c, a = near(torch.rand(100, 3), dirs, torch.rand(100, 1))
    with torch.no_grad():
        cand = near.lookup[0].long()
        sites = near.unit_sites()[0]
        picked = cand[cell_of_direction(dirs, 4)]  # (n, k)
        logits = 50.0 * (sites[picked] * dirs[:, None]).sum(-1)
        ref = (torch.softmax(logits, -1) * near.colours[0][picked]).sum(-1)
    torch.testing.assert_close(c[:, 0], ref)
    torch.testing.assert_close(a[:, 0], torch.sigmoid(near.blend_logits.detach()).expand(100))


def test_loading_a_state_dict_invalidates_the_site_lookup() -> None:
    trained = NearField(num_probes=2, num_sites=32, lookup_resolution=2)
    with torch.no_grad():
        trained.sites.copy_(F.normalize(torch.randn(2, 32, 3), dim=-1))
        trained.colours.uniform_(0, 1)
    fresh = NearField(num_probes=2, num_sites=32, lookup_resolution=2).eval()
    args = (torch.rand(4, 3), random_dirs(4), torch.rand(4, 1))
    fresh(*args)  # builds a table for the Fibonacci sites
    fresh.load_state_dict(trained.state_dict())
    torch.testing.assert_close(fresh(*args), trained.eval()(*args))


@pytest.mark.parametrize("num_probes, resolution", [(128, 32), (40, 8), (6, 4)])
def test_grid_search_finds_the_exact_nearest_probes(num_probes: int, resolution: int) -> None:
    pos = torch.rand(num_probes, 3, dtype=torch.float64) * torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
    grid = NearestProbeGrid(pos, min(8, num_probes), resolution)
    pts = torch.rand(4000, 3, dtype=torch.float64) * 2.4 - 0.2  # inside and outside the grid
    idx = grid(pts)
    ref = brute_force_nearest(pts, pos, min(8, num_probes))
    dist = torch.cdist(pts, pos)
    torch.testing.assert_close(dist.gather(1, idx), dist.gather(1, ref), rtol=0, atol=1e-12)
    assert bool((dist.gather(1, idx).diff(dim=-1) >= -1e-12).all())  # nearest first


def test_moving_the_probes_rebuilds_the_search_grid() -> None:
    near = NearField(num_probes=30, num_sites=16, lookup_resolution=2)
    near.reset_positions(torch.zeros(3), torch.ones(3), torch.Generator().manual_seed(0))
    pts = torch.rand(200, 3)
    near.nearest_probes(pts)
    near.positions.copy_(torch.rand(30, 3) + 5.0)  # moved in place, behind the grid's back
    idx, _ = near.nearest_probes(pts)
    assert torch.equal(idx.T, brute_force_nearest(pts, near.positions, 8))


def test_sites_are_held_component_major_with_gradients_in_that_layout() -> None:
    """The fused Adam reads a parameter and its gradient as flat memory: both share one layout."""
    near = NearField(num_probes=3, num_sites=16, lookup_resolution=2)
    near.reset_positions(torch.zeros(3), torch.ones(3), torch.Generator().manual_seed(0))
    assert near.sites.shape == (3, 16, 3) and near.sites.permute(2, 0, 1).is_contiguous()
    c, a = near(torch.rand(20, 3), random_dirs(20), torch.rand(20, 1))
    (c.sum() + a.sum()).backward()
    assert near.sites.grad.stride() == near.sites.stride()
    restored = NearField(num_probes=3, num_sites=16, lookup_resolution=2)
    restored.load_state_dict({k: v.contiguous() for k, v in near.state_dict().items()})
    assert torch.equal(restored.sites, near.sites) and restored.sites.stride() == near.sites.stride()
