"""segmenter=classical on touching instances: piles of one colour split into their instances
(by the distance transform where they narrow, along their edges where they do not), separated
instances unchanged; the typical size and the merge step on their own."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from moomins.eval.segmentation import segmentation_scores
from moomins.init.segmentation.classical import ClassicalOptions, segment_classical
from moomins.init.segmentation.split import merge_parts, typical_area

SUPPORT, METAL = (0.45, 0.43, 0.40), (0.75, 0.75, 0.78)


def _hexagon(shape: tuple[int, int], centre: tuple[float, float], radius: float, angle: float,
             hole: float = 0.0) -> np.ndarray:
    """(H, W) bool: a regular hexagon of circumradius ``radius`` (px), with a round hole of
    ``hole`` times the radius (a nut seen face-on)."""
    t = np.radians(angle) + np.arange(6) * np.pi / 3
    corners = np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)], 1)
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, [np.round(corners * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    if hole:
        yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
        mask[(xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= (hole * radius) ** 2] = 0
    return mask > 0


def _pile(hexagons: list[tuple[float, float, float]], radius: float, hole: float = 0.0,
          greys: list[float] | None = None, size: tuple[int, int] = (160, 220),
          ) -> tuple[np.ndarray, np.ndarray]:
    """A photo of identical metal hexagons (centre x, y, angle) on the support, the later ones
    on top, each of one shade of ``greys`` (default: all alike), and their visible masks (J, H, W)."""
    rng = np.random.default_rng(0)
    image = np.full(size + (3,), SUPPORT, np.float32) + rng.normal(0, 0.01, size + (3,)).astype(np.float32)
    visible: list[np.ndarray] = []
    for k, (cx, cy, angle) in enumerate(hexagons):
        mask = _hexagon(size, (cx, cy), radius, angle, hole)
        visible = [v & ~mask for v in visible] + [mask]
        image[mask] = METAL if greys is None else np.array(METAL) * greys[k] / METAL[0]
    return np.clip(image, 0, 1), np.stack(visible)


THREE_IN_A_ROW = [(60.0, 80.0, 0.0), (112.0, 84.0, 10.0), (164.0, 78.0, 20.0)]


def test_a_row_of_three_touching_hexagons_splits_at_its_narrowings() -> None:
    image, truth = _pile(THREE_IN_A_ROW, 30.0)
    assert np.unique(cv2.connectedComponents((truth.any(0)).astype(np.uint8))[1]).size == 2  # one pile
    result = segment_classical(image, ClassicalOptions())
    scores = segmentation_scores(result.masks, truth)
    assert len(result.masks) == 3 and result.report["split"] == 2, result.report
    assert scores["iou"].min() >= 0.9, scores["iou"]


def test_a_compact_pile_without_a_narrowing_splits_along_the_edges_between_its_parts() -> None:
    # Three parts lying on each other, each facing the light differently: the union is nearly
    # convex (one distance maximum), the shading steps between the parts are the edges.
    image, truth = _pile([(80.0, 70.0, 0.0), (120.0, 75.0, 10.0), (100.0, 105.0, 20.0)], 30.0,
                         greys=[0.6, 0.8, 0.7])
    without = segment_classical(image, ClassicalOptions(edge=0.0))
    assert len(without.masks) == 1  # the distance transform alone does not split it
    result = segment_classical(image, ClassicalOptions())
    scores = segmentation_scores(result.masks, truth)
    assert len(result.masks) == 3, result.report
    assert scores["iou"].min() >= 0.95, scores["iou"]


def test_separated_instances_segment_as_without_splitting() -> None:
    image, truth = _pile([(50.0, 50.0, 0.0), (150.0, 60.0, 15.0), (90.0, 120.0, 30.0)], 24.0)
    split = segment_classical(image, ClassicalOptions())
    plain = segment_classical(image, ClassicalOptions(split=False))
    assert split.report["split"] == 0 and np.array_equal(split.masks, plain.masks)
    assert segmentation_scores(split.masks, truth)["iou"].min() >= 0.95


def test_separated_nuts_keep_the_support_seen_through_their_holes() -> None:
    centres = [(50.0, 50.0, 0.0), (150.0, 60.0, 15.0), (90.0, 120.0, 30.0)]
    image, truth = _pile(centres, 26.0, hole=0.45)
    result = segment_classical(image, ClassicalOptions())
    assert segmentation_scores(result.masks, truth)["iou"].min() >= 0.95
    assert not any(m[int(cy), int(cx)] for m in result.masks for cx, cy, _ in centres)
    filled = segment_classical(image, ClassicalOptions(max_hole=float("inf")))  # every hole filled
    assert segmentation_scores(filled.masks, truth)["iou"].max() < 0.85


def test_the_typical_area_of_a_pile_comes_from_its_distance_maxima() -> None:
    # One pile and no convex component: the median component (the pile) would be 3 instances.
    _, truth = _pile(THREE_IN_A_ROW, 30.0)
    pile = truth.any(0)
    inscribed = 30.0 * np.cos(np.pi / 6)
    assert typical_area([pile], [pile], 0.88, 2.0) == pytest.approx(np.pi * inscribed ** 2, rel=0.15)
    # Three convex components: their median area.
    separate = [truth[0], truth[1] & ~cv2.dilate(truth[0].astype(np.uint8), np.ones((5, 5))).astype(bool),
                truth[2]]
    assert typical_area(separate, separate, 0.88, 2.0) == pytest.approx(truth[0].sum(), rel=0.1)


def test_merge_joins_the_pieces_of_one_instance_but_not_two_instances() -> None:
    _, truth = _pile(THREE_IN_A_ROW[:2], 30.0)
    left, right = truth[0], truth[1]
    half = np.zeros_like(left)
    half[:, :60] = True
    area = float(left.sum())
    merged = merge_parts([left & half, left & ~half, right], area, 1.3, 0.88)
    assert len(merged) == 2 and any(np.array_equal(m, left) for m in merged)
    assert len(merge_parts([left, right], area, 1.3, 0.88)) == 2
