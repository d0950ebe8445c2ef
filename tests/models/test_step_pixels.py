"""A training step's loss on its pixel domain equals the whole-image loss, and so do the gradients
that reach every parameter (the exactness argument of moomins.pixel_domain, end to end)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from moomins.build import build_system
from moomins.datamodules.multi_instance import InstanceDropoutDataset
from moomins.datamodules.readers import load_scene
from moomins.losses import distortion_loss, mask_bce_loss, normal_consistency_loss, photometric_loss, total_loss
from moomins.registry import INITIALISERS
from moomins.schedule import LossTerms
from tests.conftest import compose_config
from moomins.rasterizers.cpu import cpu_available


def whole_image_loss(system, rendered, item) -> torch.Tensor:  # noqa: ANN001
    """L of Eq. "Final Loss" on whole images, as the training step computed it before pixel domains."""
    out, cfg = rendered.raster, system.config.loss
    estimate = item.render(rendered.image(), out.alpha)
    terms = {"photometric": photometric_loss(estimate, item.target, cfg.lambda_ssim),
             "mask": mask_bce_loss(out.alpha, item.m_a_kept, ignore=item.band),
             "normal": normal_consistency_loss(out.normal, out.median_depth, out.alpha, system.K),
             "distortion": distortion_loss(out.distortion)}
    return total_loss(terms, vars(cfg.weights))[0]


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=pytest.mark.skipif(
    not cpu_available(), reason="the cpu rasterizer does not build here"))])
def test_the_loss_on_the_pixel_domain_equals_the_whole_image_loss(tiny_die_scene_dir: Path, backend: str) -> None:
    cfg = compose_config(["data=bop", f"data.scene_dir={tiny_die_scene_dir}", "trainer.max_steps=10",
                          f"rasterizer={backend}", "model=moomins", "model.surfels.count=400",
                          "model.mask_band_px=1"])
    scene = load_scene(cfg.data)
    system = build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
    item = InstanceDropoutDataset(scene, steps=10, instance_dropout=0.5, background="random", seed=3,
                                  mask_band_px=1)[2]
    assert 0 < item.kept_index.numel() < scene.J
    phase = dataclasses.replace(system.schedule.phase(0), blur_px=0.0, diffuse_only=False,
                                losses=LossTerms(True, True, True, True))
    params = [p for p in system.parameters() if p.requires_grad]

    def loss_and_grads(pixels: bool) -> tuple[torch.Tensor, list[torch.Tensor]]:
        system.zero_grad(set_to_none=True)
        rendered = system.render(item.kept_index, diffuse_only=False, support=item.support() if pixels else None)
        loss = system.loss(rendered, item, phase)[0] if pixels else whole_image_loss(system, rendered, item)
        loss.backward()
        assert pixels == (rendered.pixels.n < scene.height * scene.width)
        return loss.detach(), [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in params]

    full, full_grads = loss_and_grads(False)
    on_pixels, pixel_grads = loss_and_grads(True)
    torch.testing.assert_close(on_pixels, full, rtol=1e-5, atol=0.0)
    assert any(float(g.abs().max()) > 0 for g in full_grads)
    for a, b in zip(pixel_grads, full_grads):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6 * float(b.abs().max()) + 1e-12)
