"""The "torch" backend against the dense float64 reference, finite differences and closed forms."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from moomins.rasterizers import RasterInputs, get_rasterizer
from moomins.rasterizers.base import ndc_from_pixels
from moomins.rasterizers.torch.backend import rasterize_torch
from tests.rasterizers import scenes
from tests.rasterizers.dense_reference import dense_rasterize
from tests.rasterizers.scenes import OUTPUT_KEYS, loss_weights, output, rel_err, weighted_loss

FAMILIES = sorted(scenes.FAMILIES)
TOL = 1e-5


def _leaves(scene: RasterInputs) -> tuple[RasterInputs, dict[str, torch.Tensor]]:
    """The scene with its differentiable inputs replaced by fresh leaves, and those leaves."""
    names = ["means", "quats", "scales", "opacities", "features"] + (["background"] if scene.background is not None else [])
    leaves = {name: getattr(scene, name).clone().requires_grad_(True) for name in names}
    return replace(scene, **leaves), leaves


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("family", FAMILIES)
def test_forward_matches_dense_reference(family: str, seed: int) -> None:
    scene = scenes.FAMILIES[family](seed)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    ref = dense_rasterize(*scene.args(), **scene.kwargs())
    for key in OUTPUT_KEYS:
        assert output(out, key).shape == ref[key].shape, key
        assert rel_err(output(out, key), ref[key]) <= TOL, (family, key)
    # Every surfel that contributes somewhere is flagged visible (radius > 0).
    assert bool((out.visible | ~ref["hit"]).all())
    assert ref["alpha"].max() > 0.3  # the scene is not empty


def test_families_reach_their_hard_cases() -> None:
    """Guards that the scene families still exercise what they are named after."""
    stop = scenes.one_tile_stop(0)
    ref = dense_rasterize(*stop.args(), **stop.kwargs())
    # Every pixel of the 4x4 tile ends at T within one step of the 1e-4 stop.
    assert float(ref["transmittance"][:4, :4].max()) < 1e-3
    near = scenes.near_plane(0)
    assert bool((near.means[:, 2] < near.near).any()) and bool((near.means[:, 2] > near.near).any())
    # ... and surfels in front of it whose footprint reaches behind it (the per-pair depth test)
    cut = scenes.contributing_pairs(near, apply_near=False) & ~scenes.contributing_pairs(near)
    assert bool(cut[near.means[:, 2] > near.near].any())
    off = scenes.off_screen(0)
    px = off.means[:, 0] / off.means[:, 2] * off.K[0, 0] + off.K[0, 2]
    assert bool((px < 0).any() | (px > off.width - 1).any())


def test_low_pass_term_wins_for_edge_on_surfels() -> None:
    """Edge-on surfels render (through rho_2d) with centre depth, and match the reference."""
    scene = scenes.edge_on(0)
    # the two exactly edge-on ones (det M = 0)
    scene = replace(scene, **{name: getattr(scene, name)[:2].clone()
                              for name in ("means", "quats", "scales", "opacities", "features")})
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    ref = dense_rasterize(*scene.args(), **scene.kwargs())
    assert float(out.alpha.detach().max()) > 0.05
    for key in OUTPUT_KEYS:
        assert rel_err(output(out, key), ref[key]) <= TOL, key
    covered = out.alpha[..., 0] > 0
    depths = out.depth[..., 0][covered]
    centre_depths = scene.means[:, 2]
    # each covered pixel's depth is a blend of the two centre depths
    assert bool((depths >= centre_depths.min() - 1e-12).all() & (depths <= centre_depths.max() + 1e-12).all())


@pytest.mark.parametrize("family", FAMILIES)
def test_gradients_match_dense_reference(family: str) -> None:
    scene = scenes.FAMILIES[family](3)
    weights = loss_weights(scene)
    scene, leaves = _leaves(scene)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    grads = torch.autograd.grad(weighted_loss(out, weights), list(leaves.values()) + [out.means2d])
    shift = torch.zeros(scene.n_surfels, 2, dtype=torch.float64, requires_grad=True)
    ref = dense_rasterize(*scene.args(), **scene.kwargs(), means2d_shift=shift)
    ref_grads = torch.autograd.grad(weighted_loss(ref, weights), list(leaves.values()) + [shift])
    for name, g, r in zip(list(leaves) + ["means2d"], grads, ref_grads):
        assert rel_err(g, r) <= TOL, (family, name)
    assert float(ref_grads[0].abs().max()) > 0  # the check is not vacuous


@pytest.mark.parametrize("key", OUTPUT_KEYS)
def test_gradient_of_each_output_alone(key: str) -> None:
    """One output in the loss at a time (the backward skips terms whose gradient is zero)."""
    scene = scenes.mixed(4)
    weights = {key: loss_weights(scene)[key]}
    scene, leaves = _leaves(scene)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    grads = torch.autograd.grad(weighted_loss(out, weights), list(leaves.values()) + [out.means2d])
    shift = torch.zeros(scene.n_surfels, 2, dtype=torch.float64, requires_grad=True)
    ref = dense_rasterize(*scene.args(), **scene.kwargs(), means2d_shift=shift)
    ref_grads = torch.autograd.grad(weighted_loss(ref, weights), list(leaves.values()) + [shift],
                                    allow_unused=True)
    ref_grads = [torch.zeros_like(g) if r is None else r for g, r in zip(grads, ref_grads)]
    # Some inputs have an exactly zero true gradient (the median depth ignores the scales):
    # errors are bounded relative to the loss's overall gradient scale.
    scale = max(float(r.abs().max()) for r in ref_grads)
    assert scale > 0
    for name, g, r in zip(list(leaves) + ["means2d"], grads, ref_grads):
        assert float((g - r).abs().max()) <= TOL * max(float(r.abs().max()), 1e-6 * scale), (key, name)


@pytest.mark.parametrize("family", ["overlapping", "edge_on", "mixed", "one_tile_stop"])
def test_gradients_match_finite_differences(family: str) -> None:
    """Central differences in float64 along a random direction per input."""
    scene = scenes.FAMILIES[family](5)
    weights = loss_weights(scene, 1)
    scene, leaves = _leaves(scene)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    grads = torch.autograd.grad(weighted_loss(out, weights), list(leaves.values()))
    g = torch.Generator().manual_seed(7)
    eps = 1e-6
    for (name, leaf), grad in zip(leaves.items(), grads):
        direction = torch.randn(leaf.shape, generator=g, dtype=torch.float64)
        if family == "edge_on" and leaf.shape[0] == scene.n_surfels:
            # Its two exactly edge-on surfels sit on a true discontinuity: moving them flips the
            # side they face (n . p changes sign), hence their normal. Keep them fixed.
            direction[:2] = 0.0
        values = []
        for sign in (1.0, -1.0):
            with torch.no_grad():
                moved = replace(scene, **{name: leaf + sign * eps * direction})
                values.append(float(weighted_loss(rasterize_torch(*moved.args(), **moved.kwargs()), weights)))
        fd = (values[0] - values[1]) / (2 * eps)
        analytic = float((grad * direction).sum())
        assert abs(fd - analytic) <= 1e-5 * max(1.0, abs(analytic)), (family, name, fd, analytic)


def test_means2d_grad_is_gradient_wrt_projected_centres() -> None:
    """means2d.grad = dL/d(projected centre in NDC), centres moved parallel to the image plane:
    checked against finite differences of the dense reference's explicit centre shift."""
    scene = scenes.overlapping(4)
    weights = loss_weights(scene, 2)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    weighted_loss(out, weights).backward()
    grad = out.means2d.grad
    assert grad is not None and grad.shape == (scene.n_surfels, 2)
    centres = (scene.means @ scene.K.T)[:, :2] / scene.means[:, 2:3]
    assert rel_err(out.means2d, ndc_from_pixels(centres, scene.width, scene.height)) < 1e-12
    eps = 1e-6
    for i in torch.argsort(grad.abs().amax(1), descending=True)[:4].tolist():
        for axis in range(2):
            shift = torch.zeros(scene.n_surfels, 2, dtype=torch.float64)
            shift[i, axis] = eps
            plus = float(weighted_loss(dense_rasterize(*scene.args(), **scene.kwargs(), means2d_shift=shift), weights))
            minus = float(weighted_loss(dense_rasterize(*scene.args(), **scene.kwargs(), means2d_shift=-shift), weights))
            fd = (plus - minus) / (2 * eps)
            assert abs(fd - float(grad[i, axis])) <= 1e-5 * max(1.0, abs(fd)), (i, axis)


@pytest.mark.parametrize("sigma, lowpass, opacity, offset", [
    (0.4, False, 0.8, (0.3, -0.2)),
    (0.05, True, 0.8, (0.3, -0.2)),
    (0.6, False, 1.0, (0.0, 0.0)),  # centred on a pixel with o = 1: alpha clamps at 0.99 there
])
def test_fronto_parallel_surfel_closed_form(sigma: float, lowpass: bool, opacity: float,
                                            offset: tuple[float, float]) -> None:
    """alpha = min(0.99, o exp(-|d|^2 / (2 s^2))), s = f sigma / z (3D term), or o exp(-|d|^2)
    (low-pass term), cut below 1/255; depth z everywhere; normal (0,0,-1) alpha; no distortion."""
    scene = scenes.fronto_parallel(sigma=sigma, opacity=opacity, offset=offset)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    f, z, o = float(scene.K[0, 0]), float(scene.means[0, 2]), float(scene.opacities[0])
    centre = (scene.means[0] @ scene.K.T)[:2] / z
    ys, xs = torch.meshgrid(torch.arange(scene.height, dtype=torch.float64),
                            torch.arange(scene.width, dtype=torch.float64), indexing="ij")
    d2 = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2
    s_px = f * sigma / z
    rho = torch.minimum(d2 / s_px ** 2, 2.0 * d2)
    assert bool(((2.0 * d2 < d2 / s_px ** 2) | (d2 == 0)).all()) == lowpass
    alpha = (o * torch.exp(-rho / 2)).clamp_max(0.99)
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    assert rel_err(out.alpha[..., 0], alpha) < 1e-12
    assert rel_err(out.features, alpha[..., None] * scene.features[0]) < 1e-12
    assert rel_err(out.normal, alpha[..., None] * torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)) < 1e-12
    covered = alpha > 0
    assert torch.allclose(out.depth[..., 0][covered], torch.full_like(alpha[covered], z), rtol=1e-12)
    assert torch.allclose(out.median_depth[..., 0][covered], torch.full_like(alpha[covered], z), rtol=1e-12)
    assert bool((out.depth[..., 0][~covered] == 0).all())
    assert float(out.distortion.detach().abs().max()) < 1e-20
    assert int(covered.sum()) > 9
    if opacity == 1.0:
        assert float(out.alpha.detach().max()) == pytest.approx(0.99, abs=1e-15)


def test_transmittance_stop_closed_form() -> None:
    """Five identical fronto-parallel surfels stacked in depth, alpha 0.95 at the centre pixel:
    T after three is 1.25e-4, the fourth would take it below 1e-4, so it and the fifth are not
    added (the 2DGS rule: the stopping pair itself is excluded)."""
    base = scenes.fronto_parallel(width=9, height=9, sigma=0.5, opacity=0.95, offset=(0.0, 0.0))
    n = 5
    depths = torch.tensor([2.0, 2.1, 2.2, 2.3, 2.4], dtype=torch.float64)
    means = base.means.repeat(n, 1) / base.means[0, 2] * depths[:, None]
    feats = torch.eye(n, dtype=torch.float64)
    scales = base.scales.repeat(n, 1) * (depths / depths[0])[:, None]  # same pixel footprint
    scene = RasterInputs(means, base.quats.repeat(n, 1), scales, base.opacities.repeat(n), feats,
                         base.K, base.width, base.height)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    c = 4  # the centre pixel, where every alpha is exactly 0.95
    expected = torch.tensor([0.95, 0.05 * 0.95, 0.0025 * 0.95, 0.0, 0.0], dtype=torch.float64)
    assert rel_err(out.features[c, c], expected) < 1e-12
    assert math.isclose(float(out.alpha.detach()[c, c, 0]), 1 - 1.25e-4, rel_tol=1e-12)
    ref = dense_rasterize(*scene.args(), **scene.kwargs())
    for key in OUTPUT_KEYS:
        assert rel_err(output(out, key), ref[key]) <= TOL, key


@pytest.mark.parametrize("knobs", [
    {"tile": 2, "block": 3, "memory_budget_mb": 0.001},
    {"tile": 8, "block": 64},
    {"tile": 4, "block": 1, "memory_budget_mb": 0.01},
    {"workers": 1},
    {"workers": 3, "memory_budget_mb": 0.02},  # many chunks over three threads
])
def test_tiling_and_memory_budget_do_not_change_results(knobs: dict) -> None:
    """Chunks, blocks, tile sizes and worker threads are bookkeeping: results stay the same."""
    scene = scenes.mixed(2)
    weights = loss_weights(scene)
    scene, leaves = _leaves(scene)
    results = []
    for kw in ({}, knobs):
        out = rasterize_torch(*scene.args(), **scene.kwargs(), **kw)
        grads = torch.autograd.grad(weighted_loss(out, weights), list(leaves.values()))
        results.append(([output(out, k) for k in OUTPUT_KEYS], grads))
    for a, b in zip(results[0][0] + list(results[0][1]), results[1][0] + list(results[1][1])):
        assert rel_err(b, a) < 1e-12


def test_float32_inputs_match_reference_closely() -> None:
    scene = scenes.overlapping(1)
    f32 = scene.to(torch.float32)
    out = rasterize_torch(*f32.args(), **f32.kwargs())
    ref = dense_rasterize(*scene.args(), **scene.kwargs())
    assert out.features.dtype == torch.float32
    for key in ("features", "alpha", "normal", "depth", "median_depth"):
        assert rel_err(output(out, key), ref[key]) < 1e-4, key


def test_empty_and_invisible_scenes_give_background() -> None:
    scene = scenes.mixed(0)
    means = scene.means.clone()
    means[:, 2] = -1.0  # everything behind the camera
    scene = replace(scene, means=means)
    out = rasterize_torch(*scene.args(), **scene.kwargs())
    assert not bool(out.visible.any())
    assert torch.equal(out.alpha, torch.zeros_like(out.alpha))
    assert torch.allclose(out.features, scene.background.expand_as(out.features))
    assert out.meta.n_pairs == 0


def test_contract_metadata_and_registry() -> None:
    scene = scenes.mixed(1)
    out = get_rasterizer("torch")(*scene.args(), **scene.kwargs())
    assert out.meta.backend == "torch"
    assert out.meta.centers.shape == (scene.n_surfels, 2) and out.meta.depths.shape == (scene.n_surfels,)
    assert out.meta.n_pairs > 0
    assert out.means2d.requires_grad and out.visible.dtype == torch.bool
    single = scene.features[:, :1].contiguous()
    one = rasterize_torch(scene.means, scene.quats, scene.scales, scene.opacities, single, scene.K,
                          scene.width, scene.height, near=scene.near, far=scene.far)
    assert one.features.shape == (scene.height, scene.width, 1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_same_code_runs_on_cuda() -> None:
    scene = scenes.mixed(0)
    cpu = rasterize_torch(*scene.args(), **scene.kwargs())
    gpu_scene = scene.to(torch.float64, "cuda")
    gpu = rasterize_torch(*gpu_scene.args(), **gpu_scene.kwargs())
    for key in OUTPUT_KEYS:
        assert rel_err(output(gpu, key), output(cpu, key)) < 1e-10, key


def test_working_memory_is_set_by_the_budget_not_the_image(monkeypatch: pytest.MonkeyPatch) -> None:
    """The per-pair buffers (the workspaces) stay within memory_budget_mb at any image size;
    a bigger image only means more chunks."""
    from moomins.rasterizers.torch import pairs as torch_pairs
    from moomins.rasterizers.torch.parallel import clear_cached

    clear_cached()  # workspaces kept from earlier calls hold their (larger) budgets
    peaks: list[int] = []
    live: dict[int, object] = {}  # the workspaces of one pass (forward, or backward), all workers
    original = torch_pairs.Workspace.get

    def tracking_get(self, name, shape):
        out = original(self, name, shape)
        live[id(self)] = self
        peaks.append(sum(b.numel() * b.element_size() for ws in live.values() for b in ws._buffers.values()))
        return out

    monkeypatch.setattr(torch_pairs.Workspace, "get", tracking_get)
    budget_mb = 0.05  # below one 16-entry block of a 4x4 tile in float64 per worker: L shrinks
    for size in (24, 96):
        scene = scenes.mixed(3, n=60, width=size, height=size)
        scene, leaves = _leaves(replace(scene, scales=scene.scales * size / 14))
        out = rasterize_torch(*scene.args(), **scene.kwargs(), memory_budget_mb=budget_mb)
        assert max(peaks) <= budget_mb * 2**20, size
        peaks.clear()
        live.clear()
        torch.autograd.grad(weighted_loss(out, loss_weights(scene)), list(leaves.values()))
        assert max(peaks) <= budget_mb * 2**20, size
        if size == 96:
            assert out.meta.n_pairs * 8 * 20 > 20 * budget_mb * 2**20  # they would not have fit
        peaks.clear()
        live.clear()
    clear_cached()


def test_thread_count_is_restored_after_forward_and_backward() -> None:
    """The backend runs its own ops with one intra-op thread (see rasterizers/torch/parallel.py) and must hand
    the caller's setting back: after forward, after backward of two renders in one loss, and
    after a backward that asks only for means2d."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        scene = scenes.mixed(0)
        scene, leaves = _leaves(scene)
        a = rasterize_torch(*scene.args(), **scene.kwargs())
        b = rasterize_torch(*scene.args(), **scene.kwargs())
        assert torch.get_num_threads() == 2
        (a.features.sum() + b.alpha.sum()).backward()
        assert torch.get_num_threads() == 2
        assert leaves["means"].grad is not None
        c = rasterize_torch(*scene.args(), **scene.kwargs())
        torch.autograd.grad(c.alpha.sum(), [c.means2d])
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
