"""The gsplat wrapper: clear failure without CUDA, its mapping onto the contract (checked with a
stand-in for gsplat on CPU), and parity with the torch backend where CUDA and gsplat exist."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from moomins.errors import BackendUnavailableError
from moomins.rasterizers import get_rasterizer
from moomins.rasterizers.base import ndc_from_pixels
from moomins.rasterizers.gsplat_backend import _rasterize, gsplat_unavailable_reason, rasterize_gsplat
from moomins.rasterizers.torch.backend import rasterize_torch
from tests.rasterizers import scenes
from tests.rasterizers.scenes import rel_err

GSPLAT_WHY = gsplat_unavailable_reason()


def test_fails_at_once_with_one_clear_message_naming_torch() -> None:
    scene = scenes.mixed(0).to(torch.float32)  # CPU tensors: never runnable by gsplat
    with pytest.raises(BackendUnavailableError) as info:
        get_rasterizer("gsplat")(*scene.args(), **scene.kwargs())
    message = str(info.value)
    assert "rasterizer=torch" in message and "gsplat" in message
    assert "\n" not in message


class _FakeGsplat:
    """Records its inputs and returns tensors shaped like gsplat 1.5.3's rasterization_2dgs."""

    def __init__(self) -> None:
        self.kwargs: dict = {}
        self.args: tuple = ()

    def __call__(self, means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs):
        self.args, self.kwargs = (means, quats, scales, opacities, colors, viewmats, Ks, width, height), kwargs
        n, d = means.shape[0], colors.shape[-1]
        self.densify = torch.zeros(1, n, 2, requires_grad=True)
        self.densify_weight = torch.arange(2 * n, dtype=torch.float32).reshape(1, n, 2)
        depth = means[:, 2]
        base = torch.ones(1, height, width, d + 1)
        base[..., d] = 7.0  # the expected-depth channel
        couple = (self.densify * self.densify_weight).sum() + colors.sum() * 0 + depth.sum() * 0
        render_colors = base + couple
        centres = (means @ Ks[0].T)[:, :2] / depth[:, None]
        meta = {
            "means2d": centres[None], "depths": depth[None], "gradient_2dgs": self.densify,
            "radii": torch.tensor([[[2, 3]] + [[0, 0]] * (n - 1)], dtype=torch.int32),
            "tiles_per_gauss": torch.tensor([[1] * n]), "tile_size": 16,
        }
        ones = torch.ones(1, height, width, 1)
        return (render_colors, ones * 0.5, torch.ones(1, height, width, 3) * 0.25, None,
                ones * 0.125, ones * 3.0, meta)


def test_mapping_onto_the_contract_with_a_stand_in_for_gsplat() -> None:
    scene = scenes.mixed(0).to(torch.float32)
    fake = _FakeGsplat()
    out = _rasterize(fake, scene)
    means, quats, scales, opac, colors, viewmats, ks, width, height = fake.args
    # K is shifted by +0.5 px inside the backend only.
    assert torch.allclose(ks[0, :2, 2], scene.K[:2, 2] + 0.5)
    assert torch.equal(ks[0, :2, :2], scene.K[:2, :2])
    assert scales.shape == (scene.n_surfels, 3) and torch.equal(scales[:, :2], scene.scales)
    assert colors.shape == (1, scene.n_surfels, scene.features.shape[1])
    assert torch.equal(viewmats[0], torch.eye(4))
    assert fake.kwargs["render_mode"] == "RGB+ED" and fake.kwargs["distloss"] is True
    assert torch.equal(fake.kwargs["backgrounds"][0], scene.background)
    assert fake.kwargs["near_plane"] == scene.near and fake.kwargs["far_plane"] == scene.far
    # Outputs: colour channels, the expected-depth channel, and the rest, without the camera axis.
    d = scene.features.shape[1]
    assert out.features.shape == (scene.height, scene.width, d)
    assert float(out.depth.detach().max()) == 7.0 and out.depth.shape == (scene.height, scene.width, 1)
    assert float(out.alpha.max()) == 0.5 and float(out.distortion.max()) == 0.125
    assert float(out.median_depth.max()) == 3.0 and out.normal.shape == (scene.height, scene.width, 3)
    assert out.visible.tolist() == [True] + [False] * (scene.n_surfels - 1)
    # Centres come back in moomins' convention; means2d is their NDC.
    centres = (scene.means @ scene.K.T)[:, :2] / scene.means[:, 2:3]
    assert torch.allclose(out.meta.centers, centres, atol=1e-4)
    assert torch.allclose(out.means2d, ndc_from_pixels(centres, scene.width, scene.height), atol=1e-5)
    # means2d.grad is gsplat's pixel-space densification gradient times (W/2, H/2).
    out.features.sum().backward()
    pixel_grad = fake.densify.grad[0]
    expected = pixel_grad * torch.tensor([scene.width / 2, scene.height / 2])
    assert out.means2d.grad is not None and torch.allclose(out.means2d.grad, expected)
    assert float(pixel_grad.abs().sum()) > 0
    assert out.meta.backend == "gsplat" and out.meta.n_pairs == scene.n_surfels * 256


@pytest.mark.skipif(GSPLAT_WHY is not None, reason=f"gsplat parity needs CUDA and gsplat: {GSPLAT_WHY}")
def test_parity_with_torch_backend_on_cuda() -> None:
    """Only what both define: colour, alpha and normals, on surfels that are not edge-on, far from
    the near plane and below gsplat's 0.999 / 2DGS's 0.99 alpha clamps. gsplat's 3-sigma footprint
    cut drops pairs with alpha < o exp(-4.5) that the contract keeps, so the bound is loose."""
    scene = scenes.overlapping(0)
    scene = replace(scene, opacities=scene.opacities.clamp_max(0.9),
                    quats=scenes.quats_with_normal(-scene.means, torch.Generator().manual_seed(0)))
    cuda = scene.to(torch.float32, "cuda")
    ours = rasterize_torch(*cuda.args(), **cuda.kwargs())
    theirs = rasterize_gsplat(*cuda.args(), **cuda.kwargs())
    for key in ("features", "alpha", "normal"):
        a, b = getattr(theirs, key).detach().cpu(), getattr(ours, key).detach().cpu()
        assert float((a - b).abs().max()) < 3e-2, key
        assert float((a - b).abs().mean()) < 2e-3, key
    strong = ours.visible.cpu() & (scene.opacities > 0.3)
    assert bool(theirs.visible.cpu()[strong].all())
    assert rel_err(theirs.meta.centers.cpu(), ours.meta.centers.cpu()) < 1e-5
