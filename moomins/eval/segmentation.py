"""Quality of an instance segmentation against the ground truth's visible masks.

Estimated and GT instances are matched one-to-one by the assignment that maximises the summed
mask IoU (:func:`moomins.eval.correspondence.match_by_iou`). The mean IoU is over ALL GT
instances: a GT instance left unmatched counts 0, so merging two touching instances into one
mask costs the second one entirely. An estimate is "matched" when its IoU reaches
``match_iou`` (0.5: then no two estimates can claim the same GT instance); the others are
fragments or false positives.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from moomins.eval.correspondence import match_by_iou


def segmentation_scores(est_masks: np.ndarray, gt_masks: np.ndarray,
                        match_iou: float = 0.5) -> dict[str, Any]:
    """est (J, H, W), gt (G, H, W) bool → ``{"gt", "found", "matched", "mean_iou", "unmatched",
    "iou"}``: counts, the mean over the G GT instances of their matched IoU, the estimates whose
    IoU stays below ``match_iou``, and the (G,) IoU of each GT instance (0 where unmatched)."""
    gt_masks = np.asarray(gt_masks, bool)
    est_masks = np.asarray(est_masks, bool).reshape((-1,) + gt_masks.shape[1:])
    G, J = len(gt_masks), len(est_masks)
    per_gt = np.zeros(G)
    if G and J:
        gt_index, iou = match_by_iou(est_masks, gt_masks, one_to_one=True)
        hit = gt_index >= 0
        per_gt[gt_index[hit]] = iou[hit]
    matched = int((per_gt >= match_iou).sum())
    return {"gt": G, "found": J, "matched": matched, "mean_iou": float(per_gt.mean()) if G else 0.0,
            "unmatched": J - matched, "iou": per_gt}
