"""Instance-dropout masks and the masked reference and render (MooMIns Sec. 4.4, Eqs. 1-3).

Pure tensor functions, importing only torch and :mod:`moomins.pixel_domain`: the datamodule (which
may not import the model) and the model both use them.

Notation (Sec. 4.4 "Instance Dropout"): Q is the set of kept instances, D the dropped ones;
M_v,j / M_a,j the visible / amodal reference mask of instance j.

    M_v,drop  = OR_{d in D} M_v,d          M_v,kept = OR_{q in Q} M_v,q
    M_a,kept  = OR_{q in Q} M_a,q          M_diff,kept = M_a,kept AND NOT M_v,kept

Random background. The paper composites both images over a random background colour bg, drawn
anew each step, and omits it from Eqs. 1-3 "for the sake of clarity". Written out:

    I_ref,mask = I_ref ⊙ M_v,kept + bg ⊙ (1 − M_v,kept)                          (Eq. 1)
    I_est,mask = keep ⊙ C_pre + bg ⊙ (1 − keep ⊙ α),  keep = (1 − M_diff,kept)(1 − M_v,drop)
                                                                                  (Eqs. 2-3)

with C_pre the premultiplied shaded colour (no background) and α the rendered opacity
(M_a,kept^est of the paper). Why the background enters exactly this way:
- A pixel masked out on the render side (keep = 0: a kept instance hidden by the bin or by a
  dropped instance) is exactly bg there, and so is the reference (M_v,kept = 0 there): the pixel
  carries no loss and no gradient, whatever the surfels do behind the occluder.
- A background pixel outside every mask has keep = 1: the render is its colour composited over
  bg, C_pre + (1 − α) bg, compared with bg itself. Any opacity there shows as a difference from a
  colour that changes every step, so a surfel cannot "hide" by being black (or any fixed colour),
  the random-background argument of GaussianObject and the paper.
- Inside the visible masks of kept instances (keep = 1, M_v,kept = 1) the render composited over
  bg is compared with the photo: under-opaque surfels let bg through and are penalised.

Masks are float tensors in {0, 1} of shape (H, W) (or (H, W, 1)); images are (H, W, C).
Visible masks of different instances are assumed disjoint (a pixel shows one instance).
Eqs. 1-3 act pixel by pixel, so the same functions take the pixel arrays (n, C) and masks (n,)
or (n, 1) of a :class:`~moomins.pixel_domain.PixelDomain`.

:class:`MaskedTargets` is the reference side of one masked pair (Eq. 1 and the masks Eqs. 2-3
need), made by :func:`masked_targets` for a training step (the datamodule) and for the
renders of instance removal and image logging; :meth:`MaskedTargets.render` is the render side;
:meth:`MaskedTargets.on` gives both on the pixels of a domain (:class:`PixelTargets`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from moomins.pixel_domain import PixelDomain


def _as_channel_mask(mask: Tensor, like: Tensor) -> Tensor:
    """A mask with or without the channel axis of ``like`` ((H, W) or (H, W, 1) for images (H, W, C);
    (n,) or (n, 1) for the pixel arrays (n, C) of a domain), with that axis, in the dtype of ``like``."""
    if mask.dim() == like.dim() - 1:
        mask = mask[..., None]
    return mask.to(like.dtype)


def aggregate_masks(visible: Tensor, amodal: Tensor, kept: Tensor) -> dict[str, Tensor]:
    """The aggregated masks of instance dropout (Sec. 4.4 "Instance Dropout").

    Args:
        visible: (J, H, W) visible masks M_v,j (bool or {0, 1}).
        amodal: (J, H, W) amodal masks M_a,j.
        kept: (J,) bool, True for the kept instances Q.

    Returns:
        dict of float32 (H, W) masks in {0, 1}: ``m_v_kept``, ``m_a_kept``, ``m_diff_kept``
        (= M_a,kept AND NOT M_v,kept) and ``m_v_drop``.
    """
    if visible.shape != amodal.shape or visible.dim() != 3 or tuple(kept.shape) != (visible.shape[0],):
        raise ValueError(
            f"aggregate_masks: need visible, amodal (J, H, W) and kept (J,), got "
            f"{tuple(visible.shape)}, {tuple(amodal.shape)}, {tuple(kept.shape)}"
        )
    vis, amo, keep = visible.bool(), amodal.bool(), kept.bool()
    m_v_kept = vis[keep].any(dim=0)
    m_a_kept = amo[keep].any(dim=0)
    m_v_drop = vis[~keep].any(dim=0)
    # any() over an empty selection is False everywhere: no kept or no dropped instance is fine.
    return {
        "m_v_kept": m_v_kept.float(),
        "m_a_kept": m_a_kept.float(),
        "m_diff_kept": (m_a_kept & ~m_v_kept).float(),
        "m_v_drop": m_v_drop.float(),
    }


# Instances per int64 word of InstanceMaskBits (the sign bit stays clear).
WORD_BITS = 63


@dataclass
class InstanceMaskBits:
    """The visible and amodal masks of J instances packed as bits: bit ``j % 63`` of word ``j // 63``
    of a pixel is set where instance j's mask covers it. :meth:`aggregate` gives the masks of
    :func:`aggregate_masks` with two whole-image operations per 63 instances instead of a pass over
    every kept instance's mask (a training item is built every step; measured 4x faster for 20
    instances at 320x240)."""

    visible: Tensor  # (words, H, W) int64
    amodal: Tensor  # (words, H, W) int64
    count: int  # J

    @classmethod
    def of(cls, visible: Tensor, amodal: Tensor) -> "InstanceMaskBits":
        """Pack (J, H, W) visible and amodal masks (bool or {0, 1})."""
        if visible.shape != amodal.shape or visible.dim() != 3:
            raise ValueError(f"InstanceMaskBits: need visible, amodal (J, H, W), got {tuple(visible.shape)}, "
                             f"{tuple(amodal.shape)}")

        def pack(masks: Tensor) -> Tensor:
            words = torch.zeros((-(-masks.shape[0] // WORD_BITS),) + tuple(masks.shape[1:]), dtype=torch.int64)
            for j in range(masks.shape[0]):
                words[j // WORD_BITS] |= masks[j].bool().to(torch.int64) << (j % WORD_BITS)
            return words

        return cls(pack(visible), pack(amodal), int(visible.shape[0]))

    def union(self, planes: Tensor, selected: Tensor) -> Tensor:
        """(H, W) bool: OR of the masks in ``planes`` (``self.visible`` or ``self.amodal``) of the
        ``selected`` (J,) bool instances."""
        out = torch.zeros(planes.shape[1:], dtype=torch.bool)
        chosen = torch.nonzero(selected.cpu()).squeeze(1).tolist()
        for w in range(planes.shape[0]):
            word = sum(1 << (j % WORD_BITS) for j in chosen if j // WORD_BITS == w)
            if word:
                out |= (planes[w] & word) != 0
        return out

    def aggregate(self, kept: Tensor) -> dict[str, Tensor]:
        """:func:`aggregate_masks` of these masks for the kept set ``kept`` (J,) bool."""
        if tuple(kept.shape) != (self.count,):
            raise ValueError(f"InstanceMaskBits.aggregate: kept must have shape ({self.count},), got {tuple(kept.shape)}")
        keep = kept.bool()
        m_v_kept, m_a_kept = self.union(self.visible, keep), self.union(self.amodal, keep)
        return {
            "m_v_kept": m_v_kept.float(),
            "m_a_kept": m_a_kept.float(),
            "m_diff_kept": (m_a_kept & ~m_v_kept).float(),
            "m_v_drop": self.union(self.visible, ~keep).float(),
        }


def _grow(mask: Tensor, radius: int) -> Tensor:
    """(H, W) bool: the pixels within ``radius`` (a square window) of ``mask`` (H, W) bool; pixels
    beyond the image border count as outside the mask."""
    out = mask.clone()
    for s in range(1, radius + 1):
        out[:, s:] |= mask[:, :-s]
        out[:, :-s] |= mask[:, s:]
    rows = out.clone()
    for s in range(1, radius + 1):
        out[s:] |= rows[:-s]
        out[:-s] |= rows[s:]
    return out


def boundary_band(mask: Tensor, width_px: int) -> Tensor:
    """(H, W) float: 1 on pixels within ``width_px`` of the mask's boundary (both sides), else 0.

    Not in the paper: a binary mask samples a continuous silhouette at pixel centres, and the
    rendered alpha of splats is spread by about a pixel (each surfel's own extent, and the 2DGS
    low-pass filter that keeps every splat at least ~1 px wide). On objects a few tens of pixels
    across, asking alpha to be exactly 1 / 0 on the pixels next to the boundary biases the poses
    (silhouettes ~1 px too large are "fixed" by moving instances away from the camera). The
    mask loss therefore ignores this band; 0 disables it.
    """
    m = mask.reshape(mask.shape[-2:] if mask.dim() == 2 else mask.shape[:2]) > 0
    if width_px <= 0:
        return torch.zeros(m.shape)
    # Within width_px of both the mask and its complement: the mask grown minus the mask shrunk.
    return (_grow(m, int(width_px)) & _grow(~m, int(width_px))).float()


def masked_reference(image: Tensor, m_v_kept: Tensor, background: Tensor) -> Tensor:
    """I_ref,mask = I_ref ⊙ M_v,kept + bg ⊙ (1 − M_v,kept), Eq. (1) of MooMIns Sec. 4.4 with its background.

    Args:
        image: (H, W, C) reference photo.
        m_v_kept: (H, W) visible masks of the kept instances.
        background: (C,) this step's random background colour.

    Returns:
        (H, W, C).
    """
    # The two terms of the sum as a selection: the same values in one pass (m is 0 or 1).
    m = _as_channel_mask(m_v_kept, image)
    return torch.where(m > 0, image, background.to(image.dtype))


def masked_render(c_pre: Tensor, alpha: Tensor, m_diff_kept: Tensor, m_v_drop: Tensor, background: Tensor) -> Tensor:
    """I_est,mask = keep ⊙ C_pre + bg ⊙ (1 − keep ⊙ α), Eqs. (2)-(3) of MooMIns Sec. 4.4 with the background.

    keep = (1 − M_diff,kept)(1 − M_v,drop): Eq. 2 removes kept instances' parts hidden by outside
    objects (the bin), Eq. 3 removes parts hidden by dropped instances.

    Args:
        c_pre: (H, W, C) premultiplied shaded colour, rendered without background.
        alpha: (H, W, 1) rendered opacity.
        m_diff_kept: (H, W) M_a,kept AND NOT M_v,kept.
        m_v_drop: (H, W) visible masks of the dropped instances.
        background: (C,) this step's random background colour (the same as the reference's).

    Returns:
        (H, W, C).
    """
    keep = (1.0 - _as_channel_mask(m_diff_kept, c_pre)) * (1.0 - _as_channel_mask(m_v_drop, c_pre))
    return keep * c_pre + background.to(c_pre.dtype) * (1.0 - keep * alpha)


@dataclass
class MaskedTargets:
    """The reference side of one masked pair of Eqs. 1-3: the kept set Q, its masks and I_ref,mask.

    A dataclass of tensors, so that Lightning moves it to the model's device as a batch.
    """

    step: Tensor  # () long: the training step this item is for (-1 outside training)
    kept: Tensor  # (J,) bool: Q
    kept_index: Tensor  # (Q,) long
    background: Tensor  # (C,) this step's background colour
    target: Tensor  # (H, W, C) I_ref,mask (Eq. 1)
    m_v_kept: Tensor  # (H, W) M_v,kept
    m_a_kept: Tensor  # (H, W) M_a,kept
    m_diff_kept: Tensor  # (H, W) M_a,kept AND NOT M_v,kept
    m_v_drop: Tensor  # (H, W) M_v,drop
    band: Tensor  # (H, W) the mask-boundary band the mask loss ignores (zeros: none)

    def render(self, c_pre: Tensor, alpha: Tensor) -> Tensor:
        """I_est,mask for these targets (Eqs. 2-3, :func:`masked_render`); c_pre (H, W, C), alpha (H, W, 1)."""
        return masked_render(c_pre, alpha, self.m_diff_kept, self.m_v_drop, self.background)

    def support(self) -> Tensor:
        """(H, W) bool: where the masks are not all zero (M_a,kept, M_v,kept or the band); the target
        is the background everywhere else, and the mask loss has its constant there."""
        return (self.m_a_kept > 0) | (self.m_v_kept > 0) | (self.band > 0)

    def on(self, domain: PixelDomain) -> "PixelTargets":
        """These targets on the pixels of ``domain``."""
        def pick(mask: Tensor) -> Tensor:
            return domain.gather(mask[..., None])

        return PixelTargets(background=self.background, target=domain.gather(self.target),
                            m_a_kept=pick(self.m_a_kept), m_diff_kept=pick(self.m_diff_kept),
                            m_v_drop=pick(self.m_v_drop), band=pick(self.band))


@dataclass
class PixelTargets:
    """:class:`MaskedTargets` on the pixels of a domain: arrays (n, C) and (n, 1) in its order."""

    background: Tensor  # (C,)
    target: Tensor  # (n, C) I_ref,mask (Eq. 1)
    m_a_kept: Tensor  # (n, 1)
    m_diff_kept: Tensor  # (n, 1)
    m_v_drop: Tensor  # (n, 1)
    band: Tensor  # (n, 1)

    def render(self, c_pre: Tensor, alpha: Tensor) -> Tensor:
        """I_est,mask (n, C) (Eqs. 2-3, :func:`masked_render`) of c_pre (n, C) and alpha (n, 1)."""
        return masked_render(c_pre, alpha, self.m_diff_kept, self.m_v_drop, self.background)


def masked_targets(image: Tensor, visible: Tensor, amodal: Tensor, kept: Tensor, background: Tensor,
                   band_px: int = 0, step: int = -1) -> MaskedTargets:
    """The :class:`MaskedTargets` of the kept set ``kept`` (J,) bool over ``background`` (C,).

    image (H, W, C); visible, amodal (J, H, W). D is every instance not in Q, removed ones
    included: their pixels show something the canonical object must not explain, so they mask
    the render like dropped ones. ``band_px``: width of the mask-boundary band (0: none).
    """
    return targets_from_masks(image, aggregate_masks(visible, amodal, kept), kept, background, band_px, step)


def targets_from_masks(image: Tensor, masks: dict[str, Tensor], kept: Tensor, background: Tensor,
                       band_px: int = 0, step: int = -1) -> MaskedTargets:
    """:func:`masked_targets` from the aggregated ``masks`` of the kept set ``kept`` (:func:`aggregate_masks`
    or :meth:`InstanceMaskBits.aggregate`)."""
    return MaskedTargets(
        step=torch.tensor(int(step)),
        kept=kept,
        kept_index=torch.nonzero(kept, as_tuple=False).squeeze(1),
        background=background,
        target=masked_reference(image, masks["m_v_kept"], background),
        band=boundary_band(masks["m_a_kept"], band_px),
        **masks,
    )
