"""Loss terms against independent references; the final-loss schedule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from skimage.metrics import structural_similarity

from moomins.configs.model import LossStarts, LossWeights
from moomins.losses import (
    distortion_loss,
    l1_loss,
    mask_bce_loss,
    normal_consistency_loss,
    normals_from_depth,
    photometric_loss,
    ssim_map,
    total_loss,
)
from moomins.schedule import LOSS_TERMS

K = torch.tensor([[20.0, 0.0, 7.0], [0.0, 22.0, 5.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def smooth_pair(h: int = 24, w: int = 30, c: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    base = F.interpolate(torch.rand(1, c, 6, 8, dtype=torch.float64), size=(h, w), mode="bilinear")[0]
    est = base.permute(1, 2, 0)
    ref = (est + 0.1 * torch.randn_like(est)).clamp(0, 1)
    return est, ref


@pytest.mark.parametrize("channels", [1, 3])
def test_ssim_matches_skimage_on_interior_pixels(channels: int) -> None:
    est, ref = smooth_pair(c=channels)
    ours = ssim_map(est, ref)
    assert ours.shape == est.shape
    _, full = structural_similarity(
        est.numpy(), ref.numpy(), gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
        data_range=1.0, channel_axis=-1, full=True,
    )
    np.testing.assert_allclose(ours[5:-5, 5:-5].numpy(), full[5:-5, 5:-5], atol=1e-6)


def test_ssim_of_constant_images_is_the_luminance_term() -> None:
    a, b = 0.3, 0.6
    c1 = 0.01**2
    out = ssim_map(torch.full((15, 15, 1), a, dtype=torch.float64), torch.full((15, 15, 1), b, dtype=torch.float64))
    torch.testing.assert_close(out, torch.full_like(out, (2 * a * b + c1) / (a * a + b * b + c1)))


def test_photometric_loss_combines_l1_and_dssim() -> None:
    est, ref = smooth_pair(c=1)
    l1 = float((est - ref).abs().mean())
    _, full = structural_similarity(
        est[..., 0].numpy(), ref[..., 0].numpy(), gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
        data_range=1.0, full=True,
    )
    ssim_inner = float(ssim_map(est, ref)[5:-5, 5:-5].mean())
    np.testing.assert_allclose(ssim_inner, full[5:-5, 5:-5].mean(), atol=1e-6)
    expected = 0.8 * l1 + 0.2 * (1 - float(ssim_map(est, ref).mean()))
    assert float(photometric_loss(est, ref, 0.2)) == pytest.approx(expected, abs=1e-12)
    assert float(photometric_loss(est, ref, lam=0.0)) == pytest.approx(l1, abs=1e-12)
    assert float(l1_loss(est, ref)) == pytest.approx(l1, abs=1e-12)
    assert float(photometric_loss(ref, ref, 0.2)) == pytest.approx(0.0, abs=1e-9)
    est32 = est.float().requires_grad_(True)
    photometric_loss(est32, ref.float(), 0.2).backward()
    assert est32.grad is not None and bool(torch.isfinite(est32.grad).all())


def test_mask_bce_by_hand_and_clamped() -> None:
    alpha = torch.tensor([[0.9, 0.2], [0.5, 0.0]]).reshape(2, 2, 1)
    m = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    eps = 1e-6
    by_hand = -(math.log(0.9) + math.log(0.8) + math.log(0.5) + math.log(eps)) / 4
    assert float(mask_bce_loss(alpha, m)) == pytest.approx(by_hand, rel=1e-5)
    ones = torch.ones(2, 2, 1, requires_grad=True)
    loss = mask_bce_loss(ones, torch.zeros(2, 2))
    assert math.isfinite(float(loss.detach()))
    loss.backward()
    assert bool(torch.isfinite(ones.grad).all())


def plane_depth(n: torch.Tensor, d: float, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth of the plane n·X = d seen through K: X = t·ray, depth = t (ray z = 1)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    rays = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1) @ torch.linalg.inv(K).T
    return (d / (rays @ n))[..., None], rays


def test_normals_of_a_tilted_plane_are_exact_and_face_the_camera() -> None:
    n = F.normalize(torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64), dim=0)
    depth, rays = plane_depth(n, -3.0, 11, 14)
    assert bool((depth > 0).all())
    normals = normals_from_depth(depth, K)
    torch.testing.assert_close(normals[1:-1, 1:-1], n.expand(9, 12, 3))
    assert bool(((normals[1:-1, 1:-1] * rays[1:-1, 1:-1]).sum(-1) < 0).all())
    assert bool((normals[0] == 0).all()) and bool((normals[:, -1] == 0).all())
    # The same plane with its normal given the other way round: still facing the camera.
    torch.testing.assert_close(normals_from_depth(plane_depth(-n, 3.0, 11, 14)[0], K), normals)


def test_normals_next_to_empty_pixels_are_zero() -> None:
    n = F.normalize(torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), dim=0)
    depth, _ = plane_depth(n, -2.0, 8, 8)
    depth[3, 4] = 0.0
    normals = normals_from_depth(depth, K)
    for y, x in ((3, 4), (2, 4), (4, 4), (3, 3), (3, 5)):
        assert bool((normals[y, x] == 0).all())
    torch.testing.assert_close(normals[2, 2], n)


def test_normal_consistency_loss_values_and_gradients() -> None:
    n = F.normalize(torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64), dim=0)
    depth, _ = plane_depth(n, -3.0, 10, 10)
    alpha = torch.ones(10, 10, 1, dtype=torch.float64)
    rendered = n.expand(10, 10, 3)
    border = 36 / 100  # n_surf = 0 on the border: error 1 there, 0 inside
    assert float(normal_consistency_loss(rendered, depth, alpha, K)) == pytest.approx(border)
    assert float(normal_consistency_loss(-rendered, depth, alpha, K)) == pytest.approx(border + 2 * 64 / 100)
    # alpha weights n_surf but carries no gradient; depth and the rendered normal do.
    a = torch.full((5, 5, 1), 0.7, dtype=torch.float64, requires_grad=True)
    dep = (torch.rand(5, 5, 1, dtype=torch.float64) + 2.0).requires_grad_(True)
    nrm = torch.randn(5, 5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d, r: normal_consistency_loss(r, d, a, K), (dep, nrm))
    normal_consistency_loss(nrm, dep, a, K).backward()
    assert a.grad is None
    # No NaN gradients next to empty pixels.
    dep2 = dep.detach().clone()
    dep2[2, 2] = 0.0
    dep2.requires_grad_(True)
    normal_consistency_loss(nrm.detach(), dep2, a.detach(), K).backward()
    assert bool(torch.isfinite(dep2.grad).all())


def test_distortion_loss_is_the_mean() -> None:
    dist = torch.rand(4, 5, 1)
    torch.testing.assert_close(distortion_loss(dist), dist.mean())


def _active(terms: dict, step: int, starts: dict) -> dict:
    """The terms a step computes: None before their start step (what the schedule's phase says)."""
    return {name: (value if step >= starts.get(name, 0) else None) for name, value in terms.items()}


def test_total_loss_weights_and_start_steps() -> None:
    assert vars(LossWeights()) == {"photometric": 1.0, "mask": 1.0, "normal": 0.05, "distortion": 1000.0}
    weights = vars(LossWeights())
    values = {"photometric": 0.5, "mask": 0.25, "normal": 0.2, "distortion": 1e-4}
    terms = {k: torch.tensor(v) for k, v in values.items()}
    starts = {"normal": 100, "distortion": 50}
    loss, parts = total_loss(_active(terms, 10, starts), weights)
    assert float(loss) == pytest.approx(0.75)
    assert float(parts["normal"]) == 0.0 and float(parts["distortion"]) == 0.0
    loss, parts = total_loss(_active(terms, 50, starts), weights)
    assert float(loss) == pytest.approx(0.75 + 0.1) and float(parts["distortion"]) == pytest.approx(0.1)
    loss, parts = total_loss(_active(terms, 100, starts), weights)
    assert float(loss) == pytest.approx(0.75 + 0.1 + 0.01) and float(parts["normal"]) == pytest.approx(0.01)
    loss, _ = total_loss(_active(terms, 0, starts), {**weights, "mask": 2.0})
    assert float(loss) == pytest.approx(1.0)
    # Terms that are off are not computed; a term without a weight is refused.
    total_loss({"photometric": terms["photometric"], "normal": None}, weights)
    with pytest.raises(KeyError):
        total_loss({"typo": terms["mask"]}, weights)
    # 2DGS's start steps (of 30k): distortion from 3000, normal consistency from 7000
    starts = vars(LossStarts())
    assert set(starts) == set(LOSS_TERMS) and starts["normal"] == 7000 and starts["distortion"] == 3000
    assert starts["photometric"] == 0 and starts["mask"] == 0
