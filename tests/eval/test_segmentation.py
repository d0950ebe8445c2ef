"""segmentation_scores: the one-to-one mean IoU over all GT instances, against every assignment."""

from __future__ import annotations

import itertools

import numpy as np

from moomins.eval.segmentation import segmentation_scores


def _brute_force(est: np.ndarray, gt: np.ndarray) -> float:
    """The best summed IoU over every one-to-one assignment, divided by the GT count."""
    def iou(a: np.ndarray, b: np.ndarray) -> float:
        union = (a | b).sum()
        return float((a & b).sum() / union) if union else 0.0

    J, G = len(est), len(gt)
    best = 0.0
    slots = list(range(G)) + [None] * J  # an estimate may stay unassigned
    for chosen in itertools.permutations(slots, J):
        if any(g is not None and chosen.count(g) > 1 for g in chosen):
            continue
        best = max(best, sum(iou(est[j], gt[g]) for j, g in enumerate(chosen) if g is not None))
    return best / G


def test_the_mean_iou_is_the_best_assignment_over_all_gt_instances() -> None:
    rng = np.random.default_rng(0)
    for J, G in [(3, 3), (2, 4), (4, 2), (1, 3)]:
        for _ in range(3):
            gt = rng.random((G, 6, 7)) < 0.35
            est = rng.random((J, 6, 7)) < 0.35
            scores = segmentation_scores(est, gt)
            assert np.isclose(scores["mean_iou"], _brute_force(est, gt)), (J, G)
            assert scores["gt"] == G and scores["found"] == J and len(scores["iou"]) == G


def test_a_merged_pair_counts_the_second_instance_as_zero() -> None:
    gt = np.zeros((3, 10, 10), bool)
    gt[0, :, :4], gt[1, :, 4:6], gt[2, :, 8:] = True, True, True
    merged = (gt[0] | gt[1])[None]
    scores = segmentation_scores(np.concatenate([merged, gt[2:]]), gt)
    assert scores["matched"] == 2 and scores["unmatched"] == 0  # the pair matches the larger one
    assert np.allclose(scores["iou"], [40 / 60, 0.0, 1.0])
    assert np.isclose(scores["mean_iou"], (40 / 60 + 1.0) / 3)
    fragment = np.zeros((1, 10, 10), bool)
    fragment[0, :2, 6:8] = True  # on no GT instance: a false positive
    assert segmentation_scores(np.concatenate([gt, fragment]), gt)["unmatched"] == 1
    assert segmentation_scores(np.zeros((0, 10, 10), bool), gt)["mean_iou"] == 0.0
