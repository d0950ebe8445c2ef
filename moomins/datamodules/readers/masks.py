"""The policy for slightly inconsistent ground-truth masks (BOP data).

Real BOP masks are rendered and rounded per instance, so a visible mask can stick out of its
amodal mask by a pixel, and two visible masks can share a pixel on an occlusion boundary. The
scene requires visible ⊆ amodal and disjoint visible masks, so the BOP reader repairs both:

1. amodal |= visible (the amodal mask is the silhouette; a visible pixel is part of it).
2. A pixel claimed by several visible masks goes to the instance whose GT centre is nearest the
   camera (smallest t_z), the one that occludes the other on a boundary. Without GT poses there
   is no principled owner, and the masks are rejected.
3. An overlap of more than ``MAX_OVERLAP_PIXELS`` pixels and ``MAX_OVERLAP_FRACTION`` of the
   smaller of two masks is not rounding (amodal masks in ``mask_visib/``, masks of another
   image): rejected with a message. (Both bounds: a few boundary pixels are a large fraction of
   a tiny mask, and many pixels a small fraction of a large one.)

Every repair is reported in the scene's notes, so nothing changes silently.
"""

from __future__ import annotations

import numpy as np

from moomins.errors import SceneError

MAX_OVERLAP_FRACTION = 0.05
MAX_OVERLAP_PIXELS = 8


def repair_gt_masks(
    visible: np.ndarray,
    amodal: np.ndarray,
    depth_order: np.ndarray | None,
    files: list[str],
    source: str,
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Apply the module's policy.

    Args:
        visible, amodal: (J, H, W) bool, modified copies are returned.
        depth_order: (J,) GT centre depths t_z (smaller wins), or None when unknown.
        files: (J,) visible-mask file names, for messages.
        source: the scene folder, for messages.

    Returns:
        visible, amodal (J, H, W) bool satisfying the scene's invariants, and notes.
    """
    notes: list[str] = []
    stray = visible & ~amodal
    if stray.any():
        amodal = amodal | visible
        notes.append(f"added {int(stray.sum())} visible pixels missing from amodal masks "
                     "(rounding in the GT masks)")

    counts = visible.sum(axis=0, dtype=np.int32)
    shared = counts > 1
    if not shared.any():
        return visible, amodal, notes

    J = len(visible)
    areas = visible.reshape(J, -1).sum(axis=1)
    flat = visible.reshape(J, -1)[:, shared.reshape(-1)]  # (J, P) over the shared pixels only
    pair_overlap = flat.astype(np.int32) @ flat.T.astype(np.int32)
    np.fill_diagonal(pair_overlap, 0)
    smaller = np.minimum(areas[:, None], areas[None, :]).clip(min=1)
    a, b = np.unravel_index(np.argmax(pair_overlap / smaller), pair_overlap.shape)
    fraction = pair_overlap[a, b] / smaller[a, b]
    if fraction > MAX_OVERLAP_FRACTION and pair_overlap[a, b] > MAX_OVERLAP_PIXELS:
        raise SceneError(
            f"{source}: visible masks {files[a]} and {files[b]} overlap in {pair_overlap[a, b]} "
            f"pixels ({100 * fraction:.0f}% of the smaller one), more than rounding explains: "
            "check that mask_visib/ holds visible (not amodal) masks of this image"
        )
    if depth_order is None:
        raise SceneError(
            f"{source}: visible masks {files[a]} and {files[b]} overlap in {pair_overlap[a, b]} "
            "pixels and without GT poses there is no way to tell which is in front: make the "
            "visible masks disjoint"
        )
    # Give each shared pixel to its nearest claimant: rank instances by depth, keep the first.
    # Only the P shared pixels are touched, so memory stays O(J·P), not O(J·H·W).
    rank = np.argsort(np.argsort(depth_order, kind="stable"), kind="stable")
    winner = np.argmin(np.where(flat, rank[:, None], J), axis=0)  # (P,)
    visible = visible.copy()
    rows, cols = np.nonzero(shared)
    visible[:, rows, cols] = np.arange(J)[:, None] == winner[None]
    notes.append(f"gave {int(shared.sum())} pixels shared by visible masks to the instance "
                 "nearest the camera (rounding in the GT masks)")
    return visible, amodal, notes
