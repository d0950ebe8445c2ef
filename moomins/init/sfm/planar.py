"""The planar path: instances whose matches lie on one face, posed from homographies.

Objects that rest on a large face (a candy pack) show the camera one face each, so every
match between two instances lies on a plane. COLMAP's two-view geometry of a plane is
degenerate for its essential-matrix initialisation, and a flat model has the planar-pose
ambiguity in every instance (measured on the box dev scenes: benchmarks/init_diagnose.py).
Here the relative pose of two instances comes from the homography between their matches:

1. per pair, a RANSAC homography (full-frame pixels); the pair is planar when the
   homography explains its matches as well as an essential matrix does (inliers H >=
   ``planar_ratio`` x E, COLMAP's criterion) and has ``min_inliers``;
2. each homography decomposed with the known K (``cv2.decomposeHomographyMat``: up to four
   (R, t/d, n)), the solutions kept that put the matched points in front of both cameras
   (``cv2.filterHomographyDecompByVisibleRefpoints``): usually two, whose face normals
   differ. An object 5 degrees wide is seen almost affinely, so one pair's decomposition is
   noisy (median 10 degrees on the box dev scenes) and ambiguous;
3. the ambiguity is resolved by consistency over the instances: the face normal in camera
   j's frame is a property of instance j alone, so of the candidate normals that j's pairs
   give, the true one recurs and the false ones scatter. Per instance, the candidate with
   the most pairs agreeing within ``normal_agree_deg`` wins and the mean of the agreeing
   ones is its normal (:func:`instance_normals`). Per pair, the solution whose normals are
   nearest to the two instances' normals is kept, turned by the least rotation that maps
   one normal exactly onto the other;
4. instances are chained through these relative rotations (:mod:`.rotation_graph`): a
   spanning tree per connected group, rotations averaged over its cycles. Groups that show
   different faces join where an instance has reliable pairs with both (it shows two faces);
5. translation from the mask's centroid and size (apparent size ~ 1 / depth, as
   :mod:`.unregistered` does); the group's poses adjusted with its points held on the face
   plane (:mod:`.plane_adjust`), the tracks' points placed on that plane, and the group
   becomes an :class:`~.reconstruction.SfMModel` (flag ``planar``) that the initialiser
   weighs against COLMAP's models.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.plane_adjust import adjust_on_plane, plane_points
from moomins.init.sfm.reconstruction import SfMModel, project
from moomins.init.sfm.rotation_graph import Edges, average_rotations
from moomins.init.sfm.unregistered import mask_geometry


@dataclass
class PlanarOptions:
    """``init.planar``: the homography path (module docstring)."""

    enabled: bool = True  # build models from homographies and use them for flat scenes
    ransac_px: float = 2.0  # homography RANSAC threshold (full-frame px)
    min_inliers: int = 15  # a pair whose homography has fewer inliers is no edge
    planar_ratio: float = 0.8  # planar pair: H inliers >= this x E inliers (COLMAP's max_H_inlier_ratio)
    # candidate normals of one instance this close agree (box/dev/01: 12 normals, groups of 8 at
    # 8 degrees; 11 at 12 degrees, the other dev scenes unchanged)
    normal_agree_deg: float = 12.0
    min_agreeing: int = 2  # pairs that must agree on an instance's normal (itself included)
    max_residual_deg: float = 10.0  # relative rotations disagreeing more with the group are dropped
    min_group: int = 3  # smaller groups make no model
    # a COLMAP model flatter than this (depth_flip.thickness) is replaced by the planar models
    max_thickness: float = 0.1
    # the largest planar model comes first when it has at least this fraction of the largest
    # COLMAP model's instances: a pack's face group is the same group COLMAP maps, wrongly (and
    # not always flat: thickness up to 0.46 on box/dev/00); a die's one-face groups are a few
    # instances of COLMAP's 40
    min_share: float = 0.8


@dataclass
class PlanarPair:
    """One planar pair (i, j): inlier matches (M, 2) and the visible decompositions, each
    (R_ij camera i → j, face normal in camera i's frame)."""

    inliers: np.ndarray
    solutions: list[tuple[np.ndarray, np.ndarray]]


def planar_pairs(features: list[InstanceFeatures], matches: dict[tuple[int, int], np.ndarray],
                 K: np.ndarray, options: PlanarOptions) -> tuple[dict[tuple[int, int], PlanarPair], int]:
    """Steps 1-2 for every matched pair: the planar pairs, and how many pairs had a
    homography of ``min_inliers`` (planar or not)."""
    out, tested = {}, 0
    for (i, j), m in matches.items():
        if len(m) < options.min_inliers:
            continue
        a = features[i].xy[m[:, 0]].astype(np.float64)
        b = features[j].xy[m[:, 1]].astype(np.float64)
        H, h_mask = cv2.findHomography(a, b, cv2.RANSAC, options.ransac_px)
        if H is None or int(h_mask.sum()) < options.min_inliers:
            continue
        tested += 1
        _, e_mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999,
                                         threshold=0.5 * options.ransac_px)
        if e_mask is not None and h_mask.sum() < options.planar_ratio * e_mask.sum():
            continue
        inl = h_mask.ravel().astype(bool)
        _, Rs, _, ns = cv2.decomposeHomographyMat(H, K)
        # OpenCV's test wants normalised ("rectified") image coordinates.
        before, after = (cv2.undistortPoints(p[inl].reshape(-1, 1, 2), K, None).astype(np.float32)
                         for p in (a, b))
        visible = cv2.filterHomographyDecompByVisibleRefpoints(Rs, ns, before, after)
        index = [] if visible is None else np.asarray(visible).ravel().tolist()
        solutions = [(np.asarray(Rs[k], np.float64), np.asarray(ns[k], np.float64).ravel()) for k in index]
        if solutions:
            out[(i, j)] = PlanarPair(m[inl], solutions)
    return out, tested


def _candidates(pairs: dict[tuple[int, int], PlanarPair]) -> dict[int, list[tuple[int, np.ndarray]]]:
    """Per instance: (pair number, candidate face normal in its camera frame)."""
    out: dict[int, list[tuple[int, np.ndarray]]] = {}
    for p, ((i, j), pair) in enumerate(pairs.items()):
        for R, n in pair.solutions:
            out.setdefault(i, []).append((p, n / np.linalg.norm(n)))
            out.setdefault(j, []).append((p, R @ n / np.linalg.norm(n)))
    return out


def instance_normals(pairs: dict[tuple[int, int], PlanarPair], options: PlanarOptions) -> dict[int, np.ndarray]:
    """Step 3: every instance's face normal in its camera frame, where enough pairs agree."""
    cos_agree = np.cos(np.radians(options.normal_agree_deg))
    out = {}
    for j, cands in _candidates(pairs).items():
        pair_of = np.array([p for p, _ in cands])
        N = np.array([n for _, n in cands])
        similar = N @ N.T > cos_agree
        # Support: the number of DIFFERENT pairs with a candidate that agrees.
        support = np.array([len(set(pair_of[row])) for row in similar])
        best = int(np.argmax(support))
        if support[best] < options.min_agreeing:
            continue
        agree = N[similar[best]]
        mean = agree.sum(axis=0)
        out[j] = mean / np.linalg.norm(mean)
    return out


def _least_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    v, c = np.cross(a, b), float(a @ b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3)
    k = v / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    angle = np.arctan2(s, c)
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def relative_rotations(pairs: dict[tuple[int, int], PlanarPair], normals: dict[int, np.ndarray],
                       options: PlanarOptions) -> Edges:
    """Step 3, per pair: the solution agreeing with both instances' normals, snapped onto them."""
    limit = 2.0 * options.normal_agree_deg
    edges: Edges = {}
    for (i, j), pair in pairs.items():
        if i not in normals or j not in normals:
            continue
        best, best_err = None, limit
        for R, n in pair.solutions:
            n = n / np.linalg.norm(n)
            err = max(np.degrees(np.arccos(np.clip(n @ normals[i], -1, 1))),
                      np.degrees(np.arccos(np.clip((R @ n) @ normals[j], -1, 1))))
            if err < best_err:
                best, best_err = R, err
        if best is not None:
            edges[(i, j)] = (_least_rotation(best @ normals[i], normals[j]) @ best, float(len(pair.inliers)))
    return edges


def _tracks(pairs: dict[tuple[int, int], PlanarPair], group: set[int]) -> list[list[tuple[int, int]]]:
    """Tracks (lists of (instance, keypoint)) joined through the pairs' inliers within the
    group; a track that sees one instance twice is inconsistent and left out."""
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def root(x: tuple[int, int]) -> tuple[int, int]:
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for (i, j), pair in pairs.items():
        if i in group and j in group:
            for ka, kb in pair.inliers:
                parent[root((i, int(ka)))] = root((j, int(kb)))
    tracks: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for node in list(parent):
        tracks.setdefault(root(node), []).append(node)
    return [t for t in tracks.values() if len({j for j, _ in t}) == len(t)]


def mask_translations(instances: list[int], K: np.ndarray, masks: np.ndarray) -> dict[int, np.ndarray]:
    """Translations on the rays through the masks' centroids, at depths that make the
    object's apparent size (the square root of the mask's area) one unit across."""
    centroids, areas = mask_geometry(masks)
    Kinv = np.linalg.inv(K)
    return {j: K[0, 0] / np.sqrt(areas[j]) * (Kinv @ np.r_[centroids[j], 1.0]) for j in instances}


def group_model(R: dict[int, np.ndarray], t: dict[int, np.ndarray], face: np.ndarray,
                pairs: dict[tuple[int, int], PlanarPair], K: np.ndarray, features: list[InstanceFeatures],
                source: str, max_error_px: float = 4.0) -> SfMModel:
    """Step 5: one group's model; each track's point is the mean of its keypoints
    back-projected onto the face plane (tracks reprojecting worse than ``max_error_px`` are
    left out): a triangulation would put them at depths the near-affine views hardly fix."""
    Kinv = np.linalg.inv(K)
    points, op, oi, ok = [], [], [], []
    for track in _tracks(pairs, set(R)):
        X = np.mean([plane_points(R[j], t[j], face, np.r_[features[j].xy[k], 1.0][None] @ Kinv.T)[0]
                     for j, k in track], axis=0)
        errors = [np.linalg.norm(project(K, R[j], t[j], X[None])[0][0] - features[j].xy[k]) for j, k in track]
        if not np.isfinite(X).all() or max(errors) > max_error_px:
            continue
        for j, k in track:
            op.append(len(points))
            oi.append(j)
            ok.append(k)
        points.append(X)
    return SfMModel(R=dict(R), t=dict(t), points=np.asarray(points, np.float64).reshape(-1, 3),
                    obs_point=np.asarray(op, np.int64), obs_instance=np.asarray(oi, np.int64),
                    obs_keypoint=np.asarray(ok, np.int64), source=source, flags={j: "planar" for j in R})


def planar_models(features: list[InstanceFeatures], matches: dict[tuple[int, int], np.ndarray],
                  K: np.ndarray, masks: np.ndarray, options: PlanarOptions) -> tuple[list[SfMModel], dict]:
    """The planar path (module docstring): a model per group of at least ``min_group``
    instances (largest first), adjusted on its plane, and what each step found."""
    pairs, tested = planar_pairs(features, matches, K, options)
    normals = instance_normals(pairs, options)
    edges = relative_rotations(pairs, normals, options)
    inliers = {e: p.inliers for e, p in pairs.items()}
    models, residual_px = [], []
    for g, (root, rotations) in enumerate(average_rotations(edges, options.min_group, options.max_residual_deg)):
        face = sum(rotations[j].T @ normals[j] for j in rotations)  # the face normal, object frame
        face = face / np.linalg.norm(face)
        R, t, error = adjust_on_plane(rotations, mask_translations(sorted(rotations), K, masks), face, root,
                                      inliers, features, K)
        models.append(group_model(R, t, face, pairs, K, features, f"planar group {g}"))
        residual_px.append(round(error, 3))
    info = {"pairs": len(pairs), "planar_fraction": round(len(pairs) / max(tested, 1), 3),
            "normals": len(normals), "edges": len(edges), "groups": [len(m.R) for m in models],
            "residual_px": residual_px}
    return models, info
