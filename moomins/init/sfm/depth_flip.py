"""The depth-flip (Necker, mirror) ambiguity of objects seen under weak perspective.

An object 4-6 degrees wide is seen almost orthographically. Orthographic images of a rigid
point set are explained equally well by the MIRRORED point set seen by cameras whose depth
axis is flipped: with the mirror X' = 2c - X about the centroid c, camera j's pose becomes
R'_j = -H_j R_j, with H_j the reflection of camera-frame depth along the ray to the object
(I - 2 d d^T; diag(1, 1, -1) for an instance on the optical axis); every point keeps its image
position exactly under (para)orthography and almost exactly under perspective. Only the perspective part of the image
(about a pixel over the object here) tells them apart, and an incremental mapper may start
in either.

Two pieces of evidence decide, both used by :func:`resolve_model_flip`:

1. **Visibility.** A camera observes the side of the object facing it. After the mirror,
   every observed point lies on the FAR side (reflected along the ray, it is behind the
   centroid where it was in front). With a point cloud that surrounds the centroid, the fraction of
   observations in front of the object's centre is well above 1/2 for the true model and
   well below for the mirror. This is decisive whenever the instances see the object from
   several sides, and independent of the (tiny) perspective.
2. **Reprojection.** Both hypotheses are bundle-adjusted; the perspective residual is
   smaller for the true one. It decides when the visibility is inconclusive: a front
   fraction near 1/2, or a flat cloud (:func:`visibility_informative`; a box seen from its
   top has half its points in front of the centre whatever the pose).

A single instance can also sit in the wrong one of two poses that explain a nearly planar
patch (the planar-pose ambiguity): :func:`flip_instance` builds that alternative for one
instance against a fixed model, so that the caller can compare both by their evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.reconstruction import SfMModel, bundle_adjust, reprojection_errors


@dataclass
class FlipOptions:
    """``init.flip``: when visibility decides a model's flip."""

    margin: float = 0.1  # |front fraction - 0.5| above this decides by visibility (else reprojection)


def robust_centre(points: np.ndarray) -> np.ndarray:
    """The centre of the cloud: the midpoint of its 5-95 % extent per axis (a centroid
    would follow the densest face)."""
    if len(points) == 0:
        return np.zeros(3)
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return 0.5 * (lo + hi)


def _ray_reflection(p_c: np.ndarray) -> np.ndarray:
    """Householder reflection across the plane through the origin perpendicular to the ray
    towards ``p_c``: the depth flip of paraperspective (an off-axis instance is seen along its
    own ray, not along the optical axis)."""
    d = p_c / max(np.linalg.norm(p_c), 1e-12)
    return np.eye(3) - 2.0 * np.outer(d, d)


def mirror_model(model: SfMModel, centre: np.ndarray | None = None) -> SfMModel:
    """The depth-flipped twin of ``model``, same observations.

    Points X' = 2c - X; camera j: camera-frame points reflected across the plane through the
    centre's position p_j = R_j c + t_j perpendicular to its ray (H_j = I - 2 d d^T), which
    gives R'_j = -H_j R_j (a rotation) and t'_j = 2 H_j R_j c + H_j t_j - H_j p_j + p_j."""
    c = robust_centre(model.points) if centre is None else centre
    out = model.copy()
    out.points = 2.0 * c - model.points
    for j in model.R:
        R, t = model.R[j], model.t[j]
        p = R @ c + t
        Hj = _ray_reflection(p)
        out.R[j] = -Hj @ R
        out.t[j] = 2.0 * Hj @ R @ c + Hj @ t - Hj @ p + p
    out.source = model.source + " (mirrored)"
    return out


def front_fraction(model: SfMModel, centre: np.ndarray | None = None) -> dict[int, float]:
    """Per instance: the fraction of its observed points nearer to its camera than the
    object's centre, along the ray to the centre (module docstring, evidence 1)."""
    c = robust_centre(model.points) if centre is None else centre
    out = {}
    for j in model.R:
        sel = model.obs_instance == j
        if not sel.any():
            continue
        cam = model.points[model.obs_point[sel]] @ model.R[j].T + model.t[j]
        p = model.R[j] @ c + model.t[j]
        d = p / max(np.linalg.norm(p), 1e-12)
        out[j] = float(((cam - p) @ d < 0).mean())
    return out


@dataclass
class FlipDecision:
    """What :func:`resolve_model_flip` found. front: fraction of the observations in front of
    the object's centre (the mirror has 1 - front); error / error_mirror: median reprojection
    error after bundle adjustment of both (px; only when the visibility was inconclusive);
    mirrored: whether the mirror was kept; evidence: "visibility" or "reprojection"."""

    front: float
    error: float | None
    error_mirror: float | None
    mirrored: bool
    evidence: str

    def as_dict(self) -> dict:
        return {"front": round(self.front, 3), "error": self.error, "error_mirror": self.error_mirror,
                "mirrored": self.mirrored, "evidence": self.evidence}


def thickness(model: SfMModel) -> float:
    """Smallest / largest spread (singular value) of the centred cloud: 0 for a plane."""
    if model.num_points < 4:
        return 0.0
    spread = np.linalg.svd(model.points - robust_centre(model.points), compute_uv=False)
    return float(spread[-1] / max(spread[0], 1e-12))


def visibility_informative(model: SfMModel, min_thickness: float = 0.25) -> bool:
    """Whether the visibility test can decide: a flat cloud (a box's top face, one side of
    an object) has half of any camera's points in front of its centre whatever the pose."""
    return thickness(model) >= min_thickness


def observed_front_fraction(model: SfMModel) -> float:
    """Fraction of all observations whose point is nearer to its camera than the centre."""
    c = robust_centre(model.points)
    fronts, counts = [], []
    for j, f in front_fraction(model, c).items():
        fronts.append(f)
        counts.append(int((model.obs_instance == j).sum()))
    if not counts:
        return 0.5
    return float(np.average(fronts, weights=counts))


def _median_error(model: SfMModel, K: np.ndarray, features: list[InstanceFeatures]) -> float:
    errors = reprojection_errors(model, K, features)
    return float(np.median(errors)) if len(errors) else float("inf")


def resolve_model_flip(model: SfMModel, K: np.ndarray, width: int, height: int,
                       features: list[InstanceFeatures], margin: float,
                       iterations: int = 50) -> tuple[SfMModel, FlipDecision]:
    """The model or its mirror, whichever the evidence favours (module docstring).

    The visibility is measured on the model as the mapper triangulated it: a bundle
    adjustment of the mirror may fold points, which are poorly constrained in depth under
    weak perspective, to the near side and so erase the evidence."""
    front = observed_front_fraction(model)
    if abs(front - 0.5) > margin and visibility_informative(model):
        mirrored = front < 0.5
        return (mirror_model(model) if mirrored else model), FlipDecision(front, None, None, mirrored, "visibility")
    adjusted = bundle_adjust(model, K, width, height, features, iterations)
    adjusted_mirror = bundle_adjust(mirror_model(model), K, width, height, features, iterations)
    err = _median_error(adjusted, K, features)
    err_m = _median_error(adjusted_mirror, K, features)
    mirrored = err_m < err
    return (adjusted_mirror if mirrored else adjusted), FlipDecision(front, err, err_m, mirrored, "reprojection")


def flip_instance(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The other pose of one instance that explains the same image of ``points`` (N, 3, the
    object points it observes) almost as well: their camera-frame positions reflected along
    the ray across their centroid, fitted by the closest rotation (exact for a planar patch, approximate
    otherwise; a pose refinement follows). Returns (R', t')."""
    cam = points @ R.T + t
    centroid = cam.mean(axis=0)
    Hc = _ray_reflection(centroid)
    target = (cam - centroid) @ Hc.T + centroid
    X = points - points.mean(axis=0)
    Y = target - target.mean(axis=0)
    U, _, Vt = np.linalg.svd(Y.T @ X)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R2 = U @ D @ Vt
    t2 = target.mean(axis=0) - R2 @ points.mean(axis=0)
    return R2, t2
