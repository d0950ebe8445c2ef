"""Aggregated dropout masks and the masked images of MooMIns Eqs. 1-3."""

from __future__ import annotations

import itertools

import pytest
import torch

from moomins.masking import InstanceMaskBits, aggregate_masks, masked_reference, masked_render


def random_masks(j: int = 4, h: int = 6, w: int = 7) -> tuple[torch.Tensor, torch.Tensor]:
    owner = torch.randint(-1, j, (h, w))  # disjoint visible masks; -1 is background
    visible = torch.stack([owner == i for i in range(j)])
    amodal = visible | (torch.rand(j, h, w) < 0.3)
    return visible, amodal


def test_aggregate_masks_against_brute_force() -> None:
    visible, amodal = random_masks()
    kept = torch.tensor([True, False, True, False])
    out = aggregate_masks(visible, amodal, kept)
    j, h, w = visible.shape
    for y, x in itertools.product(range(h), range(w)):
        v_kept = any(visible[i, y, x] for i in range(j) if kept[i])
        a_kept = any(amodal[i, y, x] for i in range(j) if kept[i])
        v_drop = any(visible[i, y, x] for i in range(j) if not kept[i])
        assert out["m_v_kept"][y, x] == float(v_kept)
        assert out["m_a_kept"][y, x] == float(a_kept)
        assert out["m_diff_kept"][y, x] == float(a_kept and not v_kept)
        assert out["m_v_drop"][y, x] == float(v_drop)
    assert all(m.dtype == torch.float32 and m.shape == (h, w) for m in out.values())


def test_packed_masks_aggregate_as_the_masks_do_across_words() -> None:
    g = torch.Generator().manual_seed(5)
    visible = torch.rand(70, 9, 11, generator=g) < 0.1  # 70 instances: two words of 63 bits
    amodal = visible | (torch.rand(70, 9, 11, generator=g) < 0.1)
    bits = InstanceMaskBits.of(visible, amodal)
    assert bits.visible.shape == (2, 9, 11) and bits.count == 70
    for kept in (torch.rand(70, generator=g) < 0.5, torch.zeros(70, dtype=torch.bool),
                 torch.ones(70, dtype=torch.bool), torch.arange(70) == 69):
        packed, plain = bits.aggregate(kept), aggregate_masks(visible, amodal, kept)
        assert packed.keys() == plain.keys()
        for name in plain:
            assert torch.equal(packed[name], plain[name]), name


def test_aggregate_masks_with_nothing_kept_or_nothing_dropped() -> None:
    visible, amodal = random_masks()
    none = aggregate_masks(visible, amodal, torch.zeros(4, dtype=torch.bool))
    assert float(none["m_v_kept"].sum()) == 0 and float(none["m_a_kept"].sum()) == 0
    torch.testing.assert_close(none["m_v_drop"], visible.any(0).float())
    every = aggregate_masks(visible.float(), amodal.float(), torch.ones(4, dtype=torch.bool))
    assert float(every["m_v_drop"].sum()) == 0
    with pytest.raises(ValueError):
        aggregate_masks(visible, amodal[:2], torch.ones(4, dtype=torch.bool))


def test_masked_reference_is_the_photo_inside_and_background_outside() -> None:
    image = torch.rand(6, 7, 3)
    m = (torch.rand(6, 7) < 0.5).float()
    bg = torch.tensor([0.2, 0.4, 0.6])
    out = masked_reference(image, m, bg)
    inside = m.bool()
    torch.testing.assert_close(out[inside], image[inside])
    torch.testing.assert_close(out[~inside], bg.expand(int((~inside).sum()), 3))
    torch.testing.assert_close(masked_reference(image, m[..., None], bg), out)  # (H, W, 1) masks too


def test_masked_render_cases() -> None:
    c_pre = torch.rand(2, 2, 1) * 0.5
    alpha = torch.rand(2, 2, 1) * 0.9 + 0.05
    bg = torch.tensor([0.7])
    diff = torch.tensor([[0.0, 1.0], [0.0, 0.0]])
    drop = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    out = masked_render(c_pre, alpha, diff, drop, bg)
    # kept pixels: the render composited over the background
    torch.testing.assert_close(out[0, 0], c_pre[0, 0] + (1 - alpha[0, 0]) * bg)
    torch.testing.assert_close(out[1, 1], c_pre[1, 1] + (1 - alpha[1, 1]) * bg)
    # hidden by the bin (Eq. 2) or by a dropped instance (Eq. 3): exactly the background
    assert torch.equal(out[0, 1], bg) and torch.equal(out[1, 0], bg)


def test_pixels_masked_on_both_sides_carry_no_loss_and_no_gradient() -> None:
    visible, amodal = random_masks()
    kept = torch.tensor([True, False, True, True])
    masks = aggregate_masks(visible, amodal, kept)
    bg = torch.rand(3)
    image = torch.rand(6, 7, 3)
    c_pre = torch.rand(6, 7, 3, requires_grad=True)
    alpha = torch.rand(6, 7, 1, requires_grad=True)
    ref = masked_reference(image, masks["m_v_kept"], bg)
    est = masked_render(c_pre, alpha, masks["m_diff_kept"], masks["m_v_drop"], bg)
    out_both = (masks["m_diff_kept"] + masks["m_v_drop"]).bool()
    assert int(out_both.sum()) > 0
    assert torch.equal(est[out_both], ref[out_both])
    (est - ref).abs().sum().backward()
    assert bool((c_pre.grad[out_both] == 0).all()) and bool((alpha.grad[out_both] == 0).all())


def test_dark_surfels_cannot_hide_in_the_background() -> None:
    # A black, opaque surfel outside every mask: the loss there is the background colour itself,
    # which is random each step and therefore never matched by a fixed surfel colour.
    image = torch.rand(1, 1, 1)
    nothing = torch.zeros(1, 1)
    c_pre, alpha = torch.zeros(1, 1, 1), torch.ones(1, 1, 1)
    for value in (0.1, 0.5, 0.9):
        bg = torch.tensor([value])
        err = masked_render(c_pre, alpha, nothing, nothing, bg) - masked_reference(image, nothing, bg)
        torch.testing.assert_close(err.abs().reshape(()), torch.tensor(value))
    # An empty render there (alpha = 0) matches the reference for every background.
    bg = torch.rand(1)
    zero = masked_render(torch.zeros(1, 1, 1), torch.zeros(1, 1, 1), nothing, nothing, bg)
    torch.testing.assert_close(zero, masked_reference(image, nothing, bg))


def test_masked_targets_are_eq_1_and_the_masks_of_eqs_2_3() -> None:
    from moomins.masking import MaskedTargets, boundary_band, masked_targets

    visible, amodal = random_masks()
    kept = torch.tensor([True, False, True, False])
    image, bg = torch.rand(6, 7, 3), torch.rand(3)
    targets = masked_targets(image, visible, amodal, kept, bg, band_px=1, step=7)
    assert isinstance(targets, MaskedTargets) and int(targets.step) == 7
    masks = aggregate_masks(visible, amodal, kept)
    for name, mask in masks.items():
        assert torch.equal(getattr(targets, name), mask), name
    assert targets.kept_index.tolist() == [0, 2]
    assert torch.equal(targets.target, masked_reference(image, masks["m_v_kept"], bg))
    assert torch.equal(targets.band, boundary_band(masks["m_a_kept"], 1))
    c_pre, alpha = torch.rand(6, 7, 3), torch.rand(6, 7, 1)
    assert torch.equal(targets.render(c_pre, alpha),
                       masked_render(c_pre, alpha, masks["m_diff_kept"], masks["m_v_drop"], bg))
    assert float(masked_targets(image, visible, amodal, kept, bg).band.sum()) == 0  # no band by default
