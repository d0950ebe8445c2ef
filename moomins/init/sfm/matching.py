"""Matching the keypoints of every pair of instances, filtered by appearance before geometry.

Why appearance first: the instances are copies of one object, and an object with a symmetric
shape (a dodecahedral die, a box) shows faces that look alike in intensity (the same numeral
badge, the same stripe pattern) on faces related by a symmetry rotation. A match between such
faces is consistent with SOME epipolar geometry — that of the symmetric pose — so geometric
verification cannot reject it. The faces differ in colour, but the colour right at a keypoint
is often the shared white or black of the pattern (a mean-colour gate at the keypoint kept
66 % correct matches at best); the colour LAYOUT around it at the scale of a face
(:mod:`moomins.init.sfm.features`) is not: on a 40-die scene, 86 % of the wrong SIFT matches
(ratio 0.8) paired different faces; plain SIFT matching (ratio 0.8) gave 52 % correct
candidate matches, the layout gate at ratio 0.9 gives 91 % (97 % after COLMAP's verification)
and more correct matches in all (7540 against 6904).

Per pair: RootSIFT nearest neighbours in both directions (mutual), Lowe's ratio test, then
the layout gate (RMS chroma difference on the oriented grid; the layout with its mean removed
for grey images) and an optional mean-colour gate. Keypoints of simulated views are matched
only against original keypoints (both directions), the ratio test's second neighbour is taken
at another location, and matches are expressed with each location's representative keypoint.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from moomins.init.sfm.features import InstanceFeatures


@dataclass
class MatchOptions:
    """``init.matching``: the ratio test and the appearance gates of every pair of instances."""

    ratio: float = 0.9  # Lowe's ratio
    mutual: bool = True  # keep only mutual nearest neighbours
    # RMS chroma difference (Lab units) of the context grids above which a match is rejected; None: off
    context_max: float | None = 10.0
    colour_max: float | None = None  # the same for the mean colour at the keypoint; None: off
    min_matches: int = 8  # pairs with fewer matches are dropped
    # keypoints of simulated views closer than this (full-frame px) are one location for the ratio test
    duplicate_px: float = 1.0


def context_vectors(features: InstanceFeatures) -> np.ndarray | None:
    """(N, D) vectors whose Euclidean distance / sqrt(cells) is the RMS context difference."""
    if features.context is None or not len(features):
        return None
    C = features.colours.shape[1]
    grid = features.context.reshape(len(features), -1, C)
    if C == 3:
        part = grid[:, :, 1:]  # chroma only: the shading of a face changes L, not a, b
    else:
        part = grid - grid.mean(axis=1, keepdims=True)  # grey: the layout, offset removed
    cells = part.shape[1]
    return part.reshape(len(features), -1).astype(np.float64) / np.sqrt(cells)


def _ratio_nearest(similarity: np.ndarray, ratio: float, rep_cols: np.ndarray | None,
                   duplicate_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per row: the most similar column and whether it passes Lowe's ratio test.

    Unit descriptors: squared distance = 2 - 2 similarity. With ``rep_cols`` (the columns'
    location representatives), the second nearest is the nearest at ANOTHER location:
    simulated views detect the same physical keypoint several times."""
    rows = np.arange(similarity.shape[0])
    if similarity.shape[1] < 2:
        return np.zeros(len(rows), np.int64), np.zeros(len(rows), bool)
    if rep_cols is None:
        order = np.argpartition(-similarity, 1, axis=1)[:, :2]
        s_a = similarity[rows, order[:, 0]]
        s_b = similarity[rows, order[:, 1]]
        best = np.where(s_b > s_a, order[:, 1], order[:, 0])
        s1, s2 = np.maximum(s_a, s_b), np.minimum(s_a, s_b)
    else:
        best = similarity.argmax(axis=1)
        s1 = similarity[rows, best]
        near = rep_cols[None, :] == rep_cols[best][:, None]
        s2 = np.where(near, -np.inf, similarity).max(axis=1)
        s2 = np.where(np.isfinite(s2), s2, -1.0)
    return best, (2.0 - 2.0 * s1) < ratio ** 2 * (2.0 - 2.0 * s2)


def _gate(a: InstanceFeatures, b: InstanceFeatures, ia: np.ndarray, ib: np.ndarray, options: MatchOptions,
          ctx_a: np.ndarray | None, ctx_b: np.ndarray | None) -> np.ndarray:
    """Bool mask of the candidate matches (ia, ib) that pass the appearance gates."""
    ok = np.ones(len(ia), bool)
    if options.context_max is not None and len(ia) and ctx_a is not None and ctx_b is not None:
        ok &= np.linalg.norm(ctx_a[ia] - ctx_b[ib], axis=1) < options.context_max
    if options.colour_max is not None and len(ia):
        ok &= np.linalg.norm(a.colours[ia] - b.colours[ib], axis=1) < options.colour_max
    return ok


def _originals(f: InstanceFeatures) -> np.ndarray:
    return np.flatnonzero(f.view == 0) if f.view is not None else np.arange(len(f))


def _simulated(f: InstanceFeatures) -> bool:
    return f.view is not None and bool(f.view.any())


def match_pair(a: InstanceFeatures, b: InstanceFeatures, options: MatchOptions,
               ctx_a: np.ndarray | None = None, ctx_b: np.ndarray | None = None,
               similarity: np.ndarray | None = None,
               blocks: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(M, 2) int64 indices (into a, into b) of the appearance-filtered matches.

    Keypoints of simulated views (``view`` > 0, :mod:`moomins.init.sfm.features`) are matched only
    against original ones (in both directions), and every match is expressed with the
    representative keypoint of its location (``rep``), so that one location is one keypoint.
    similarity: a.descriptors @ b.descriptors.T when the caller has it already; blocks: with
    simulated views, (a originals @ b all, b originals @ a all) instead."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    ctx_a = context_vectors(a) if ctx_a is None else ctx_a
    ctx_b = context_vectors(b) if ctx_b is None else ctx_b
    if not (_simulated(a) or _simulated(b)):
        if similarity is None:
            similarity = a.descriptors @ b.descriptors.T
        best, passed = _ratio_nearest(similarity, options.ratio, None, 0.0)
        keep = passed
        if options.mutual:
            keep &= similarity.argmax(axis=0)[best] == np.arange(len(a))
        ia, ib = np.flatnonzero(keep), best[keep]
        ok = _gate(a, b, ia, ib, options, ctx_a, ctx_b)
        return np.stack([ia[ok], ib[ok]], axis=1).astype(np.int64)

    if blocks is None:
        blocks = (a.descriptors[_originals(a)] @ b.descriptors.T,
                  b.descriptors[_originals(b)] @ a.descriptors.T)
    found, scores = [], []
    for first, second, sub in ((a, b, blocks[0]), (b, a, blocks[1])):
        rows = _originals(first)
        if len(rows) < 2 or sub.shape[1] < 2:
            continue
        best, passed = _ratio_nearest(sub, options.ratio, second.rep, options.duplicate_px)
        if options.mutual:
            passed &= sub.argmax(axis=0)[best] == np.arange(len(rows))
        i_first, i_second = rows[passed], best[passed]
        scores.append(sub[np.flatnonzero(passed), best[passed]])
        found.append((i_first, i_second) if first is a else (i_second, i_first))
    if not found:
        return np.zeros((0, 2), np.int64)
    ia = np.concatenate([f[0] for f in found])
    ib = np.concatenate([f[1] for f in found])
    score = np.concatenate(scores)
    ok = _gate(a, b, ia, ib, options, ctx_a, ctx_b)
    ia, ib, score = ia[ok], ib[ok], score[ok]
    ra = a.rep[ia] if a.rep is not None else ia
    rb = b.rep[ib] if b.rep is not None else ib
    # One match per representative on each side, the most similar first.
    order = np.argsort(-score, kind="stable")
    ra, rb = ra[order], rb[order]
    _, first_a = np.unique(ra, return_index=True)
    keep = np.zeros(len(ra), bool)
    keep[first_a] = True
    _, first_b = np.unique(np.where(keep, rb, -1 - np.arange(len(rb))), return_index=True)
    keep2 = np.zeros(len(rb), bool)
    keep2[first_b] = True
    keep &= keep2
    return np.stack([ra[keep], rb[keep]], axis=1).astype(np.int64)


def match_all(features: list[InstanceFeatures], options: MatchOptions | None = None,
              pairs: list[tuple[int, int]] | None = None) -> dict[tuple[int, int], np.ndarray]:
    """Matches of every pair (i < j) with at least ``min_matches``: {(i, j): (M, 2)}."""
    options = options or MatchOptions()
    contexts = [context_vectors(f) for f in features]
    if pairs is None:
        pairs = list(combinations(range(len(features)), 2))
    by_first: dict[int, list[int]] = {}
    for i, j in pairs:
        by_first.setdefault(i, []).append(j)
    out: dict[tuple[int, int], np.ndarray] = {}
    simulated = any(_simulated(f) for f in features)
    for i, partners in sorted(by_first.items()):
        # One product per instance: many small products are slow with a threaded BLAS.
        sizes = np.cumsum([0] + [len(features[j]) for j in partners])
        if sizes[-1] == 0:
            continue
        everything = np.concatenate([features[j].descriptors for j in partners])
        if not simulated:
            similarity = features[i].descriptors @ everything.T
        else:
            originals = [features[j].descriptors[_originals(features[j])] for j in partners]
            osizes = np.cumsum([0] + [len(o) for o in originals])
            mine_o = features[i].descriptors[_originals(features[i])] @ everything.T
            theirs_o = np.concatenate(originals) @ features[i].descriptors.T
        for n, j in enumerate(partners):
            if not simulated:
                m = match_pair(features[i], features[j], options, contexts[i], contexts[j],
                               similarity=similarity[:, sizes[n]:sizes[n + 1]])
            else:
                m = match_pair(features[i], features[j], options, contexts[i], contexts[j],
                               blocks=(mine_o[:, sizes[n]:sizes[n + 1]], theirs_o[osizes[n]:osizes[n + 1]]))
            if len(m) >= options.min_matches:
                out[(i, j)] = m
    return out

