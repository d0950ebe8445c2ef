"""match_by_iou on hand-made masks: permutation, unmatched masks, ties, one-to-one."""

from __future__ import annotations

import time

import numpy as np
import torch

from moomins.eval.correspondence import mask_iou_matrix, match_by_iou


def _box(H: int, W: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_iou_matrix_by_hand() -> None:
    a = np.stack([_box(10, 10, 0, 4, 0, 4), _box(10, 10, 0, 4, 2, 6)])  # 16 px each, overlap 8
    iou = mask_iou_matrix(a, a)
    assert np.allclose(iou, [[1.0, 8 / 24], [8 / 24, 1.0]])
    empty = np.zeros((1, 10, 10), bool)
    assert mask_iou_matrix(empty, empty)[0, 0] == 0.0


def test_permutation_and_unmatched() -> None:
    H, W = 40, 50
    gt = np.stack([_box(H, W, 0, 10, 0, 10), _box(H, W, 20, 30, 0, 12), _box(H, W, 5, 15, 30, 45)])
    est = np.stack(
        [
            _box(H, W, 6, 15, 31, 45),  # GT 2, shrunk
            _box(H, W, 0, 10, 1, 11),  # GT 0, shifted by one column
            _box(H, W, 32, 40, 40, 50),  # nothing: unmatched
            _box(H, W, 21, 30, 0, 12),  # GT 1
        ]
    )
    idx, iou = match_by_iou(est, gt)
    assert idx.tolist() == [2, 0, -1, 1]
    assert np.isclose(iou[0], 9 * 14 / 150) and np.isclose(iou[1], 90 / 110) and iou[2] == 0.0
    assert np.isclose(iou[3], 108 / 120)
    idx_t, iou_t = match_by_iou(torch.from_numpy(est), torch.from_numpy(gt))  # torch input
    assert np.array_equal(idx_t, idx) and np.array_equal(iou_t, iou)


def test_highest_iou_is_many_to_one_and_hungarian_is_not() -> None:
    H, W = 20, 40
    gt = np.stack([_box(H, W, 0, 10, 0, 10), _box(H, W, 0, 10, 12, 22)])
    # Both estimates overlap GT 0 most; the second also overlaps GT 1 a little.
    est = np.stack([_box(H, W, 0, 10, 0, 10), _box(H, W, 0, 10, 4, 14)])
    idx, _ = match_by_iou(est, gt)
    assert idx.tolist() == [0, 0]  # the paper's rule
    idx1, iou1 = match_by_iou(est, gt, one_to_one=True)
    assert idx1.tolist() == [0, 1] and iou1[0] == 1.0 and np.isclose(iou1[1], 20 / 180)
    # More estimates than GT: the extra one is left at −1 by the assignment.
    est3 = np.concatenate([est, est[:1]])
    idx3, iou3 = match_by_iou(est3, gt, one_to_one=True)
    assert sorted(idx3.tolist()) == [-1, 0, 1] and iou3[idx3 == -1][0] == 0.0
    # A one-to-one assignment to a mask it does not overlap is reported as unmatched.
    far = np.stack([_box(H, W, 15, 20, 30, 40), _box(H, W, 0, 10, 0, 10)])
    assert match_by_iou(far, gt, one_to_one=True)[0].tolist() == [-1, 0]


def test_empty_sets() -> None:
    idx, iou = match_by_iou(np.zeros((3, 8, 8), bool), np.zeros((0, 8, 8), bool))
    assert idx.tolist() == [-1, -1, -1] and iou.tolist() == [0, 0, 0]
    idx, iou = match_by_iou(np.zeros((0, 8, 8), bool), np.ones((2, 8, 8), bool))
    assert idx.shape == (0,) and iou.shape == (0,)


def test_fast_for_60_masks_at_640x480() -> None:
    rng = np.random.default_rng(0)
    H, W = 480, 640
    yy, xx = np.mgrid[:H, :W]
    centres = np.c_[rng.uniform(0, W, 60), rng.uniform(0, H, 60)]
    gt = np.stack([(xx - cx) ** 2 + (yy - cy) ** 2 < 40**2 for cx, cy in centres])
    perm = rng.permutation(60)
    est = np.roll(gt[perm], 3, axis=2)  # shifted by 3 px, permuted
    t0 = time.perf_counter()
    idx, iou = match_by_iou(est, gt)
    elapsed = time.perf_counter() - t0
    # Circles overlap, but a 3 px shift keeps each one closest to itself.
    assert np.array_equal(idx, perm) and iou.min() > 0.8  # border circles are clipped
    assert elapsed < 1.0, elapsed  # ~0.1 s on one shared core
