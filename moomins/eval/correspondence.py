"""Correspondence of estimated instances to ground-truth instances by mask IoU (paper Sec. 5.1).

The paper's rule: "we assign each SAM3 mask to the GT mask with the highest Intersection over
Union". It is many-to-one (two estimated masks may pick the same GT instance); the optional
one-to-one variant solves the assignment that maximises the summed IoU (Hungarian method).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from scipy.optimize import linear_sum_assignment


def _flat_sparse(masks: np.ndarray | torch.Tensor, name: str) -> sp.csr_matrix:
    if isinstance(masks, torch.Tensor):
        masks = masks.detach().cpu().numpy()
    masks = np.asarray(masks)
    if masks.ndim != 3:
        raise ValueError(f"{name} must be (N,H,W) masks, got shape {masks.shape}")
    flat = masks.reshape(masks.shape[0], masks.shape[1] * masks.shape[2]).astype(bool, copy=False)
    # Masks cover a few percent of the image each: a sparse product counts only covered pixels.
    rows, cols = np.nonzero(flat)
    return sp.csr_matrix((np.ones(len(rows), np.int64), (rows, cols)), shape=flat.shape)


def mask_iou_matrix(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor) -> np.ndarray:
    """IoU of every pair of masks: a (J,H,W), b (G,H,W) boolean (or 0/1) → (J,G) float64.

    The IoU of two empty masks is 0 (there is nothing to match).
    """
    A, B = _flat_sparse(a, "a"), _flat_sparse(b, "b")
    if A.shape[1] != B.shape[1]:
        raise ValueError(f"masks of different image sizes: {np.shape(a)} and {np.shape(b)}")
    inter = (A @ B.T).toarray().astype(np.float64)
    area_a = np.asarray(A.sum(axis=1), dtype=np.float64)  # (J,1)
    area_b = np.asarray(B.sum(axis=1), dtype=np.float64).T  # (1,G)
    union = area_a + area_b - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def match_by_iou(
    est_masks: np.ndarray | torch.Tensor,
    gt_masks: np.ndarray | torch.Tensor,
    one_to_one: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth instance of every estimated instance, by mask IoU.

    est_masks (J,H,W), gt_masks (G,H,W) boolean. Returns gt_index (J,) int64, the GT mask of
    highest IoU for each estimated mask (lowest index on ties; −1 where the IoU with every GT
    mask is 0), and iou (J,) float64, that IoU (0 where unmatched).

    one_to_one=True: each GT mask is used at most once, maximising the summed IoU
    (scipy.optimize.linear_sum_assignment); estimates left without a GT mask, or assigned one
    they do not overlap, get −1.
    """
    iou = mask_iou_matrix(est_masks, gt_masks)
    J, G = iou.shape
    gt_index = np.full(J, -1, dtype=np.int64)
    if G == 0 or J == 0:
        return gt_index, np.zeros(J)
    if one_to_one:
        rows, cols = linear_sum_assignment(iou, maximize=True)
        gt_index[rows] = cols
    else:
        gt_index = iou.argmax(axis=1)
    best = iou[np.arange(J), np.maximum(gt_index, 0)]
    best = np.where(gt_index >= 0, best, 0.0)
    gt_index = np.where(best > 0, gt_index, -1)
    return gt_index, best
