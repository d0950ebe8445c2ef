"""The loss terms on a pixel domain equal the full-image ones, in value and gradient (float64)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from moomins.losses import (
    distortion_loss,
    mask_bce_loss,
    normal_consistency_loss,
    normals_from_depth,
    photometric_loss,
)
from moomins.pixel_domain import PixelDomain, reflect_index
from moomins.pixel_losses import (
    distortion_loss_on,
    mask_bce_loss_on,
    normal_consistency_loss_on,
    normals_from_depth_on,
    photometric_loss_on,
)

K = torch.tensor([[30.0, 0.0, 22.0], [0.0, 28.0, 17.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
H, W = 37, 45  # not multiples of the tile size: partial tiles at the right and bottom


def dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """The pixels within ``radius`` (Chebyshev distance) of ``mask`` (H, W) bool."""
    k = 2 * radius + 1
    return F.max_pool2d(mask.double()[None, None], k, stride=1, padding=radius)[0, 0] > 0


def blobs(generator: torch.Generator, count: int = 4) -> torch.Tensor:
    """(H, W) bool: a few discs, one of them cut by the image border."""
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    mask = torch.zeros(H, W, dtype=torch.bool)
    centres = torch.rand(count, 2, generator=generator) * torch.tensor([H, W])
    centres[0] = torch.tensor([1.0, W - 2.0])
    for (cy, cx), r in zip(centres.tolist(), (torch.rand(count, generator=generator) * 5 + 3).tolist()):
        mask |= (ys - cy) ** 2 + (xs - cx) ** 2 <= r * r
    return mask


def scene(channels: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Images that are the background outside a domain (as a masked render and photo are)."""
    g = torch.Generator().manual_seed(seed)
    rendered, target = blobs(g), blobs(g)
    background = torch.rand(channels, generator=g, dtype=torch.float64)

    def over_background(where: torch.Tensor) -> torch.Tensor:
        values = torch.rand(H, W, channels, generator=g, dtype=torch.float64)
        return torch.where(where[..., None], values, background)

    alpha = torch.where(rendered, torch.rand(H, W, generator=g, dtype=torch.float64) * 0.98 + 0.01, 0.0)
    depth = torch.where(rendered, 2.0 + torch.rand(H, W, generator=g, dtype=torch.float64) * 0.1, 0.0)
    normal = torch.where(rendered[..., None], torch.randn(H, W, 3, generator=g, dtype=torch.float64), 0.0)
    return {"est": over_background(rendered), "ref": over_background(target), "background": background,
            "alpha": alpha[..., None], "mask": target.double(), "band": (dilate(target, 1) & ~target).double(),
            "depth": depth[..., None], "normal": normal,
            "distortion": torch.where(rendered, torch.rand(H, W, generator=g, dtype=torch.float64), 0.0)[..., None],
            "domain": rendered | dilate(target, 1)}


def compare(full_fn, domain_fn, images: dict[str, torch.Tensor], names: list[str], domain: PixelDomain,
            fixed: tuple[str, ...] = ()) -> None:
    """Equal values, and equal gradients w.r.t. every input ``names`` on the domain's pixels
    (``fixed``: inputs without gradient)."""
    leaves_full = {k: images[k].clone().requires_grad_(True) for k in names}
    full = full_fn(**leaves_full, **{k: images[k] for k in fixed})
    full.backward()
    leaves_dom = {k: domain.gather(images[k]).clone().requires_grad_(True) for k in names}
    on = domain_fn(**leaves_dom, **{k: domain.gather(images[k]) for k in fixed})
    on.backward()
    torch.testing.assert_close(on, full, rtol=1e-12, atol=1e-13)
    for k in names:
        torch.testing.assert_close(leaves_dom[k].grad, domain.gather(leaves_full[k].grad), rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_photometric_loss_on_the_domain_equals_the_full_image(channels: int, seed: int) -> None:
    s = scene(channels, seed)
    domain = PixelDomain.of(s["domain"])
    assert 0 < domain.n < H * W
    compare(lambda est, ref: photometric_loss(est, ref, 0.2),
            lambda est, ref: photometric_loss_on(domain, est, ref, s["background"], 0.2),
            s, ["est", "ref"], domain)


def test_mask_bce_on_the_domain_equals_the_full_image() -> None:
    s = scene(1)
    domain = PixelDomain.of(s["domain"])
    compare(lambda alpha, mask, band: mask_bce_loss(alpha, mask[..., 0], ignore=band[..., 0]),
            lambda alpha, mask, band: mask_bce_loss_on(domain, alpha, mask, ignore=band),
            {**s, "mask": s["mask"][..., None], "band": s["band"][..., None]}, ["alpha"], domain,
            fixed=("mask", "band"))


def test_normal_consistency_and_distortion_on_the_domain_equal_the_full_image() -> None:
    s = scene(1, seed=2)
    domain = PixelDomain.of(s["domain"])
    torch.testing.assert_close(normals_from_depth_on(domain, domain.gather(s["depth"]), K),
                               domain.gather(normals_from_depth(s["depth"], K)), rtol=1e-12, atol=1e-12)
    compare(lambda normal, depth, alpha: normal_consistency_loss(normal, depth, alpha, K),
            lambda normal, depth, alpha: normal_consistency_loss_on(domain, normal, depth, alpha, K),
            s, ["normal", "depth"], domain, fixed=("alpha",))
    compare(distortion_loss, lambda distortion: distortion_loss_on(domain, distortion), s, ["distortion"], domain)


def test_tiles_cover_every_pixel_within_the_radius_and_mirror_at_the_border() -> None:
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[0, 3] = mask[20, 44] = True
    domain = PixelDomain.of(mask)
    patches = domain.tiles(8, 5)
    covered = torch.zeros(H + 8, W + 8, dtype=torch.bool)
    for y, x in patches.origins.tolist():
        covered[y:y + 8, x:x + 8] = True
    assert bool(covered[:H, :W][dilate(mask, 5)].all())
    assert int(patches.inside.sum()) == int(covered[:H, :W].sum())
    # A patch pixel is the slot of the (mirrored) image pixel: the first tile's row 0 reads row 0,
    # its rows above the image read rows 1..5 (torch's "reflect").
    slots = domain.slots().reshape(H, W)
    first = patches.slots[0]
    y0, x0 = patches.origins[0].tolist()
    rows = reflect_index(torch.arange(y0 - 5, y0 + 13), H)
    cols = reflect_index(torch.arange(x0 - 5, x0 + 13), W)
    assert torch.equal(first, slots[rows][:, cols])
    assert reflect_index(torch.tensor([-2, -1, 0, W - 1, W, W + 1]), W).tolist() == [2, 1, 0, W - 1, W - 2, W - 3]
    torch.testing.assert_close(F.pad(torch.arange(W, dtype=torch.float64)[None, None], (5, 5), mode="reflect")[0, 0],
                               reflect_index(torch.arange(-5, W + 5), W).double())


def test_gather_and_scatter_round_trip_with_gradients() -> None:
    s = scene(3)
    domain = PixelDomain.of(s["domain"])
    image = s["est"].clone().requires_grad_(True)
    values = domain.gather(image)
    torch.testing.assert_close(domain.scatter(values, s["background"]), s["est"])
    weights = torch.rand_like(values)
    (values * weights).sum().backward()
    expected = torch.zeros_like(s["est"]).reshape(-1, 3).index_put((domain.index,), weights).reshape(H, W, 3)
    assert torch.equal(image.grad, expected)
