"""Pose errors MRE / MTE exactly as the evo tool computes them (paper Section 5.1).

The paper evaluates poses with evo (Grupp 2017): APE after an Umeyama Sim(3) alignment. What
evo sees as a "trajectory" here is the set of instances, each one as the pose of the single
camera in that instance's object frame, T_o_c = inv(T_c_o). Concretely, for estimate and
ground truth alike (evo's ``PosePath3D.align(correct_scale=True)`` then ``APE``):

1. P_j = inv(T_c_o,j): rotation R_jᵀ, position p_j = −R_jᵀ t_j (the camera centre in the object frame);
2. (s, R, t) = Umeyama similarity with p_gt ≈ s R p_est + t over all instances
   (``evo.core.geometry.umeyama_alignment(est, ref, with_scale=True)``);
3. evo scales the estimate's positions by s and left-multiplies every pose by (R, t):
   rotation R R_est,jᵀ, position s R p_est,j + t;
4. translation error te_j = ‖p_gt,j − (s R p_est,j + t)‖ in ground-truth units
   (``PoseRelation.translation_part``); MTE = mean_j te_j;
5. rotation error re_j = angle of E_j = P_est,j⁻¹ · P_gt,j in degrees
   (``PoseRelation.rotation_angle_deg``: |log(E_j)|); MRE = mean_j re_j.

Why the inverse matters: a reconstruction's object frame is only defined up to a similarity
(SfM gauge: the object's origin, orientation and scale are arbitrary, and the scene's scale
with them). Let x_gt = σ Q y + c map the estimate's object coordinates y into the GT's, and
λ = 1/σ the estimate's scene scale. In camera-from-object form the gauge is RIGHT-multiplied:
R_est,j = R_gt,j Q and t_est,j = λ (t_gt,j + R_gt,j c), so the translations differ from the
ground truth by a vector that turns with each instance's own rotation; no single transform
of the t_j removes it, and Umeyama on them would report the gauge as translation error. In
camera-in-object form every pose is LEFT-multiplied by one and the same transform,
R_est,jᵀ = Qᵀ R_gt,jᵀ and p_est,j = (Qᵀ (p_gt,j − c)) / σ, which is precisely what the
trajectory alignment estimates and undoes (s = σ, R = Q, t = c), leaving E_j = I up to the
instance's own error.

Symmetric objects: evo has no notion of object symmetry; with the default ``symmetries=None``
the numbers are evo's, which is what the paper reports (Table 2; the paper attributes XYZ5's
higher MRE to its rotational symmetry). With ``symmetries`` the ground truth of each instance
may be replaced by any symmetric equivalent, discrete (BOP's ``symmetries_discrete``) or
continuous (``symmetries_continuous``: a rotation by any angle about an axis, solved in closed
form, :func:`optimal_twist`); see :func:`pose_errors`. That is the error a user of a symmetric
part cares about (an axially symmetric bushing's turn about its axis cannot be seen), and the
one BOP's symmetric metrics use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from moomins.geometry import rotation_angle_deg, umeyama

Alignment = Literal["sim3", "se3", "none"]


@dataclass(frozen=True)
class PoseErrors:
    """Per-instance errors and their means after alignment. J = number of instances.

    rot_deg (J,): rotation errors in degrees, in [0, 180].
    trans (J,): translation errors (camera-centre distances in the object frame), GT units.
    mre_deg, mte: the means of both (the paper's MRE and MTE).
    alignment: (s, R (3,3), t (3,)) with x_gt ≈ s R x_est + t mapping the estimate's object
        frame into the ground truth's; it is also the starting point to bring the
        reconstructed mesh into the GT object frame for the Chamfer distance.
    symmetry_index (J,) int or None: per instance, which of the given symmetries was applied
        to the GT pose (−1: the identity); None when no symmetries were given.
    """

    rot_deg: np.ndarray
    trans: np.ndarray
    mre_deg: float
    mte: float
    alignment: tuple[float, np.ndarray, np.ndarray]
    symmetry_index: np.ndarray | None = None


def _as_f64(x: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def camera_in_object(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """inv(T_c_o): rotations (J,3,3) Rᵀ and camera centres (J,3) −Rᵀ t in the object frame."""
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("jab,jb->ja", Rt, t)


def _align(p_est: np.ndarray, p_gt: np.ndarray, align: Alignment) -> tuple[float, np.ndarray, np.ndarray]:
    if align == "sim3":
        return umeyama(p_est, p_gt, with_scale=True)
    if align == "se3":
        return umeyama(p_est, p_gt, with_scale=False)
    if align == "none":
        return 1.0, np.eye(3), np.zeros(3)
    raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")


def _errors(
    R_est: np.ndarray, p_est: np.ndarray, R_gt: np.ndarray, p_gt: np.ndarray, sim3: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """Errors of camera-in-object poses (rotations (...,3,3), positions (...,3)) after sim3."""
    s, R, t = sim3
    R_al = R @ R_est  # evo: left-multiply by (R, t) after scaling the positions by s
    p_al = s * p_est @ R.T + t
    trans = np.linalg.norm(p_gt - p_al, axis=-1)
    rot = rotation_angle_deg(np.swapaxes(R_al, -1, -2) @ R_gt)  # E = est⁻¹ · ref
    return rot, trans


def _check_symmetries(symmetries: Sequence[np.ndarray]) -> np.ndarray:
    S = np.asarray([_as_f64(s) for s in symmetries], dtype=np.float64).reshape(-1, 4, 4)
    Rs = S[:, :3, :3]
    ortho = np.abs(np.swapaxes(Rs, -1, -2) @ Rs - np.eye(3)).max(initial=0.0) < 1e-6
    if not ortho or not np.all(np.linalg.det(Rs) > 0) or not np.allclose(S[:, 3], [0, 0, 0, 1]):
        raise ValueError("symmetries must be rigid 4x4 object-frame transforms (rotation + translation)")
    return S


def pose_errors(
    est_R: np.ndarray | torch.Tensor,
    est_t: np.ndarray | torch.Tensor,
    gt_R: np.ndarray | torch.Tensor,
    gt_t: np.ndarray | torch.Tensor,
    align: Alignment = "sim3",
    symmetries: Sequence[np.ndarray] | None = None,
    max_symmetry_iters: int = 20,
    continuous: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> PoseErrors:
    """MRE (degrees) and MTE (GT units) of corresponding instances, as evo's APE computes them.

    est_R (J,3,3), est_t (J,3): estimated T_c_o (any units, e.g. SfM); gt_R, gt_t: the ground
    truth T_c_o of the same instances in the same order (GT units, e.g. mm). numpy or torch.
    align: "sim3" (the paper; evo ``align(correct_scale=True)``), "se3" (``align()``, for
    metric estimates) or "none" (no alignment). "sim3"/"se3" need ≥ 3 instances whose camera
    centres are not collinear (DegenerateAlignmentError otherwise). See the module docstring
    for the exact computation and why the poses are inverted.

    symmetries: optional 4×4 object-frame transforms S_k of the GT model (x ↦ S_k x leaves
    it unchanged, BOP's ``symmetries_discrete``; sample continuous ones). The identity is
    always a candidate. Each instance's GT pose may then be replaced by T_c_o,gt · S_k: the
    alignment and the choice of k per instance alternate (align on the chosen GT positions,
    then pick per instance the k of smallest rotation error, ties by translation error) until
    the choice repeats, at most ``max_symmetry_iters`` times. The rotation error decides
    because it always sees a symmetry while the camera centre does not move under a
    rotation about an axis through it. evo has no such option; the default (None) is what
    the paper reports.

    continuous: optional continuous symmetries, each (axis (3,), offset (3,)): the model is
    unchanged by any rotation about the axis through the point ``offset`` (BOP's
    ``symmetries_continuous``, offset in GT units). Each candidate above (the identity and every
    discrete S_k) is then composed with the turn about the axis that minimises the instance's
    rotation error under the current alignment (:func:`optimal_twist`, exact, no sampling);
    only the first continuous symmetry is used (an object has at most one axis of revolution
    unless it is a sphere). ``symmetry_index`` still names the discrete candidate.
    """
    est_R, est_t, gt_R, gt_t = map(_as_f64, (est_R, est_t, gt_R, gt_t))
    J = est_R.shape[0]
    if est_R.shape != (J, 3, 3) or gt_R.shape != (J, 3, 3) or est_t.shape != (J, 3) or gt_t.shape != (J, 3):
        raise ValueError(
            "pose_errors needs est_R, gt_R (J,3,3) and est_t, gt_t (J,3) of the same J, got "
            f"{est_R.shape}, {est_t.shape}, {gt_R.shape}, {gt_t.shape}"
        )
    R_est, p_est = camera_in_object(est_R, est_t)
    R_gt, p_gt = camera_in_object(gt_R, gt_t)

    if symmetries is None and not continuous:
        sim3 = _align(p_est, p_gt, align)
        rot, trans = _errors(R_est, p_est, R_gt, p_gt, sim3)
        return PoseErrors(rot, trans, float(rot.mean()), float(trans.mean()), _as_tuple(sim3))

    S = _check_symmetries(symmetries) if symmetries else np.zeros((0, 4, 4))
    S = np.concatenate([np.eye(4)[None], S])  # candidate 0: the identity
    # Symmetric GT T_c_o · S_k inverts to S_k⁻¹ · P_gt: rotation R_kᵀ R_gt, position R_kᵀ (p_gt − t_k).
    Rk_T = np.swapaxes(S[:, :3, :3], -1, -2)  # (K,3,3)
    base_R = np.einsum("kab,jbc->kjac", Rk_T, R_gt)  # (K,J,3,3)
    base_p = np.einsum("kab,kjb->kja", Rk_T, p_gt[None] - S[:, None, :3, 3])  # (K,J,3)
    axis = None if not continuous else _check_axis(continuous[0])
    choice = np.zeros(J, dtype=np.int64)
    seen: list[np.ndarray] = []
    idx = np.arange(J)
    sim3 = _align(p_est, base_p[0], align)
    cand_R, cand_p = _twisted(base_R, base_p, R_est, sim3, axis)
    for _ in range(max_symmetry_iters):
        rot, trans = _errors(R_est[None], p_est[None], cand_R, cand_p, sim3)  # (K,J)
        # Lexicographic: rotation error (to 1e-9°, so that float noise cannot decide), then translation.
        new = np.array([np.lexsort((trans[:, j], np.round(rot[:, j], 9)))[0] for j in range(J)])
        previous_positions = cand_p[choice, idx]
        seen.append(choice)
        choice = new
        sim3 = _align(p_est, cand_p[choice, idx], align)
        if axis is not None:  # the best twist moves with the alignment: iterate to its fixed point
            cand_R, cand_p = _twisted(base_R, base_p, R_est, sim3, axis)
            if np.array_equal(choice, seen[-1]) and np.abs(cand_p[choice, idx] - previous_positions).max() < 1e-9 * (
                    1.0 + np.abs(previous_positions).max()):
                break
        elif any(np.array_equal(choice, c) for c in seen):
            break
    rot, trans = _errors(R_est, p_est, cand_R[choice, idx], cand_p[choice, idx], sim3)
    return PoseErrors(rot, trans, float(rot.mean()), float(trans.mean()), _as_tuple(sim3), choice - 1)


def _check_axis(symmetry: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    axis, offset = (_as_f64(np.asarray(v)).reshape(3) for v in symmetry)
    norm = float(np.linalg.norm(axis))
    if not np.isfinite(norm) or norm < 1e-12 or not np.all(np.isfinite(offset)):
        raise ValueError(f"a continuous symmetry needs a non-zero finite axis and a finite offset, got {symmetry}")
    return axis / norm, offset


def axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations by ``angle`` (...,) radians about the unit ``axis`` (3,) (Rodrigues)."""
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    hat = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.cos(angle) * np.eye(3) + np.sin(angle) * hat + (1.0 - np.cos(angle)) * np.outer(axis, axis)


def optimal_twist(R_aligned: np.ndarray, R_candidate: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The angle θ (...,) of the turn A(θ) about ``axis`` (object frame) that minimises the angle of
    E = R_alignedᵀ · A(θ)ᵀ R_candidate (camera-in-object rotations (...,3,3); the symmetric GT
    T_c_o · A(θ) inverts to A(θ)ᵀ P_gt).

    The angle of E is smallest where trace(E) = trace(A(θ)ᵀ N) is largest, N = R_candidate R_alignedᵀ;
    with Rodrigues' A(θ) = cos θ I + sin θ [a]x + (1 − cos θ) a aᵀ that trace is
    cos θ (tr N − aᵀNa) + sin θ tr([a]xᵀ N) + aᵀNa, largest at θ = atan2(tr([a]xᵀ N), tr N − aᵀNa).
    """
    N = R_candidate @ np.swapaxes(R_aligned, -1, -2)
    hat = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    along = np.einsum("a,...ab,b->...", axis, N, axis)
    sine = np.einsum("ba,...ba->...", hat, N)  # tr([a]xᵀ N) = Σ [a]x_ba N_ba
    return np.arctan2(sine, np.trace(N, axis1=-2, axis2=-1) - along)


def _twisted(base_R: np.ndarray, base_p: np.ndarray, R_est: np.ndarray, sim3: tuple,
             axis: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """The candidates (K,J,3,3), (K,J,3), each turned about the continuous axis by its best angle
    under ``sim3`` (unchanged without an axis). The turn about the axis through o is
    x ↦ A (x − o) + o, so the candidate's position becomes Aᵀ (p − o) + o."""
    if axis is None:
        return base_R, base_p
    direction, offset = axis
    R_aligned = sim3[1] @ R_est  # (J,3,3), as _errors aligns them
    theta = optimal_twist(R_aligned[None], base_R, direction)  # (K,J)
    A_T = np.swapaxes(axis_rotation(direction, theta), -1, -2)
    return A_T @ base_R, np.einsum("kjab,kjb->kja", A_T, base_p - offset) + offset


def errors_under_alignment(
    est_R: np.ndarray | torch.Tensor,
    est_t: np.ndarray | torch.Tensor,
    gt_R: np.ndarray | torch.Tensor,
    gt_t: np.ndarray | torch.Tensor,
    alignment: tuple,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-instance (rotation deg, translation) errors under a GIVEN alignment, not re-fitted.

    For instances that did not take part in the fit (e.g. removed ones during a run): their
    errors in the gauge the others fixed.
    """
    est_R, est_t, gt_R, gt_t = map(_as_f64, (est_R, est_t, gt_R, gt_t))
    R_est, p_est = camera_in_object(est_R, est_t)
    R_gt, p_gt = camera_in_object(gt_R, gt_t)
    return _errors(R_est, p_est, R_gt, p_gt, _as_tuple(alignment))


def object_position_errors(
    est_R: np.ndarray | torch.Tensor,
    est_t: np.ndarray | torch.Tensor,
    gt_t: np.ndarray | torch.Tensor,
    alignment: tuple,
) -> np.ndarray:
    """(J,) distances between each instance's object position in the camera frame and the truth's,
    in GT units, under a GIVEN alignment (s, Q, c) with x_gt = s Q y + c (:func:`pose_errors`).

    The point of the estimate's object frame that the alignment puts at the GT object's origin is
    y0 = Qᵀ(−c)/s; in camera j it lies at s (R_j y0 + t_j) = s t_j − R_j Qᵀ c (GT units): the GT
    origin as the estimate places it, compared with t_gt,j. So the error is the object's translation
    error as BOP and a robot see it (the camera frame, mm), free of the object frame's gauge, and not
    the camera-centre error that evo's APE on camera-in-object poses gives (``trans``): that one
    grows with the distance to the camera, |t| x the rotation error, where this one does not.
    """
    est_R, est_t, gt_t = map(_as_f64, (est_R, est_t, gt_t))
    s, Q, c = _as_tuple(alignment)
    placed = s * est_t - np.einsum("jab,b->ja", est_R, Q.T @ c)
    return np.linalg.norm(placed - gt_t, axis=-1)


def position_alignment(
    est_R: np.ndarray | torch.Tensor,
    est_t: np.ndarray | torch.Tensor,
    gt_t: np.ndarray | torch.Tensor,
    alignment: tuple,
) -> tuple[float, np.ndarray, np.ndarray]:
    """``alignment``'s rotation Q with the scale and origin (s, c) fitted to the object positions:
    min over (s, c) of sum_j |s t_j - R_j Q^T c - t_gt,j|^2 (linear least squares, 4 unknowns).

    Why: the object frame's scale and origin are a gauge. The pose alignment fits them to camera
    centres, each |t| from its object, so its origin carries |t| x the rotation errors / sqrt(J)
    (19 mm with 8 dice at 600 mm and 2.8 degrees, more than the positions' own error), and
    :func:`object_position_errors` would measure that lever arm. Fitted to the positions, the
    gauge is what the positions themselves say; the rotation (well fixed by the J rotations)
    stays the pose alignment's."""
    est_R, est_t, gt_t = map(_as_f64, (est_R, est_t, gt_t))
    _, Q, _ = _as_tuple(alignment)
    J = len(est_t)
    A = np.zeros((J, 3, 4))
    A[:, :, 0] = est_t
    A[:, :, 1:] = -est_R @ Q.T
    solution, *_ = np.linalg.lstsq(A.reshape(3 * J, 4), gt_t.reshape(3 * J), rcond=None)
    return float(solution[0]), Q, solution[1:]


def _as_tuple(sim3: tuple) -> tuple[float, np.ndarray, np.ndarray]:
    s, R, t = sim3
    return float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
