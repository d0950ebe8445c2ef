"""Merging SfM models that share instances.

COLMAP returns several models when the view graph falls apart (objects lying on different
faces see different sides of the object). Once instances of a smaller model B have been
registered into the reference model A by PnP (:mod:`.pnp`), the two models share
those instances and the similarity X_A = s Q X_B + tau between their object frames follows
from the shared virtual cameras: Q is the chordal mean of R_A,j^T R_B,j, and s, tau the least
squares fit of the camera centres C_A,j = s Q C_B,j + tau. The shared cameras must agree on Q
within ``max_rotation_deg``; otherwise B is a mirror or a wrong model and is not merged. The
merged model has B's points mapped into A's frame and B's other instances at their mapped
poses; an instance keypoint keeps only one 3D point.
"""

from __future__ import annotations

import numpy as np

from moomins.init.sfm.reconstruction import SfMModel
from moomins.init.sfm.unregistered import chordal_mean


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def similarity_from_shared(a: SfMModel, b: SfMModel, max_rotation_deg: float = 10.0,
                           ) -> tuple[float, np.ndarray, np.ndarray, float] | None:
    """(s, Q, tau, worst rotation disagreement in degrees) mapping B's frame into A's, or None
    with fewer than two shared instances or cameras that disagree."""
    shared = sorted(set(a.R) & set(b.R))
    if len(shared) < 2:
        return None
    relative = [a.R[j].T @ b.R[j] for j in shared]
    Q = chordal_mean(relative)
    worst = max(_angle_deg(Q.T @ r) for r in relative)
    if worst > max_rotation_deg:
        return None
    CA = np.array([a.camera_centre(j) for j in shared])
    CB = np.array([b.camera_centre(j) for j in shared]) @ Q.T
    mA, mB = CA.mean(axis=0), CB.mean(axis=0)
    denominator = float(((CB - mB) ** 2).sum())
    if denominator < 1e-12:
        return None
    s = float(((CA - mA) * (CB - mB)).sum() / denominator)
    if s <= 0:
        return None
    tau = mA - s * mB
    return s, Q, tau, worst


def dedupe_observations(model: SfMModel) -> SfMModel:
    """Keep one observation per (instance, keypoint): a keypoint sees one point."""
    key = model.obs_instance.astype(np.int64) * (1 << 32) + model.obs_keypoint.astype(np.int64)
    _, first = np.unique(key, return_index=True)
    keep = np.zeros(len(key), bool)
    keep[first] = True
    return model.keep_observations(keep)


def merge_into(a: SfMModel, b: SfMModel, max_rotation_deg: float = 10.0) -> tuple[SfMModel, dict] | None:
    """A with B merged in (module docstring); None when they cannot be aligned."""
    similarity = similarity_from_shared(a, b, max_rotation_deg)
    if similarity is None:
        return None
    s, Q, tau, worst = similarity
    out = a.copy()
    added = []
    for j in b.R:
        if j in out.R:
            continue
        out.R[j] = b.R[j] @ Q.T
        out.t[j] = s * b.t[j] - b.R[j] @ Q.T @ tau
        out.flags[j] = f"merged from {b.source}"
        added.append(j)
    offset = out.num_points
    out.points = np.concatenate([out.points, s * b.points @ Q.T + tau])
    if out.colours is not None and b.colours is not None:
        out.colours = np.concatenate([out.colours, b.colours])
    else:
        out.colours = None
    out.obs_point = np.concatenate([out.obs_point, b.obs_point + offset])
    out.obs_instance = np.concatenate([out.obs_instance, b.obs_instance])
    out.obs_keypoint = np.concatenate([out.obs_keypoint, b.obs_keypoint])
    out = dedupe_observations(out)
    return out, {"from": b.source, "shared": len(set(a.R) & set(b.R)), "added": added,
                 "scale": s, "rotation_disagreement_deg": worst}
