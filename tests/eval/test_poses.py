"""pose_errors against evo itself (the paper's tool), gauge invariance and symmetries."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from evo.core import metrics
from evo.core.trajectory import PosePath3D
from scipy.spatial.transform import Rotation

from moomins.eval.poses import pose_errors
from moomins.geometry import DegenerateAlignmentError, random_rotations_exact_angle


def _gt_scene(J: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """J instances in a bin 600–900 mm in front of the camera (mm), random orientations."""
    R = Rotation.random(J, random_state=rng).as_matrix()
    t = np.c_[rng.uniform(-200, 200, J), rng.uniform(-150, 150, J), rng.uniform(600, 900, J)]
    return R, t


def _regauged_estimate(
    gt_R: np.ndarray, gt_t: np.ndarray, rng: np.random.Generator, rot_noise_deg: float, pos_noise: float
) -> tuple[np.ndarray, np.ndarray]:
    """The GT seen through a random Sim(3) gauge of the object frame (scale 0.01–100) + noise.

    x_gt = σ Q y + c; camera-in-object poses P_est = G⁻¹ P_gt, then noise on P_est
    (rotation by an exact angle about a random axis; position noise in GT units).
    """
    J = len(gt_R)
    sigma = float(np.exp(rng.uniform(np.log(0.01), np.log(100))))
    Q = Rotation.random(random_state=rng).as_matrix()
    c = rng.normal(size=3) * 300
    Pg_R = np.swapaxes(gt_R, 1, 2)
    pg = -np.einsum("jab,jb->ja", Pg_R, gt_t)
    gen = torch.Generator().manual_seed(int(rng.integers(1 << 31)))
    N = random_rotations_exact_angle(J, rot_noise_deg, generator=gen).numpy()
    Pe_R = N @ Q.T @ Pg_R
    pe = ((pg - c + rng.normal(size=(J, 3)) * pos_noise) @ Q) / sigma
    est_R = np.swapaxes(Pe_R, 1, 2)
    return est_R, -np.einsum("jab,jb->ja", est_R, pe)


def _se3_list(R: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
    out = []
    for Rj, tj in zip(R, t):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rj.T, -Rj.T @ tj  # camera-in-object, as the paper feeds evo
        out.append(T)
    return out


def _evo(est_R, est_t, gt_R, gt_t, align: str):
    ref = PosePath3D(poses_se3=_se3_list(gt_R, gt_t))
    est = PosePath3D(poses_se3=_se3_list(est_R, est_t))
    sim3 = (1.0, np.eye(3), np.zeros(3))
    if align != "none":
        r, t, s = est.align(ref, correct_scale=align == "sim3")
        sim3 = (s, r, t)
    out = {}
    for name, rel in (("rot", metrics.PoseRelation.rotation_angle_deg), ("trans", metrics.PoseRelation.translation_part)):
        ape = metrics.APE(rel)
        ape.process_data((copy.deepcopy(ref), copy.deepcopy(est)))
        out[name] = ape.error
        out["m" + name] = ape.get_statistic(metrics.StatisticsType.mean)
    return out, sim3


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("noise", [(0.0, 0.0), (2.0, 5.0), (20.0, 60.0)])
@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
def test_matches_evo(seed: int, noise: tuple[float, float], align: str) -> None:
    rng = np.random.default_rng(seed)
    gt_R, gt_t = _gt_scene(int(rng.integers(3, 60)), rng)
    est_R, est_t = _regauged_estimate(gt_R, gt_t, rng, *noise)
    ours = pose_errors(est_R, est_t, gt_R, gt_t, align=align)
    ref, (s, R, t) = _evo(est_R, est_t, gt_R, gt_t, align)
    assert np.abs(ours.rot_deg - ref["rot"]).max() <= 1e-6
    assert np.abs(ours.trans - ref["trans"]).max() <= 1e-6
    assert abs(ours.mre_deg - ref["mrot"]) <= 1e-6 and abs(ours.mte - ref["mtrans"]) <= 1e-6
    s_o, R_o, t_o = ours.alignment
    assert abs(s_o - s) <= 1e-9 * s and np.abs(R_o - R).max() <= 1e-9 and np.abs(t_o - t).max() <= 1e-6
    if align == "sim3" and noise == (0.0, 0.0):  # the gauge is removed entirely
        assert ours.mre_deg < 1e-9 and ours.mte < 1e-9


def test_noise_magnitudes_come_out_without_position_noise() -> None:
    # Pure rotation noise of exactly 5° and a random gauge: every instance reports 5°.
    rng = np.random.default_rng(7)
    gt_R, gt_t = _gt_scene(40, rng)
    est_R, est_t = _regauged_estimate(gt_R, gt_t, rng, 5.0, 0.0)
    # The rotation noise was put on the camera-in-object rotation with the position kept, so
    # the alignment is exact and the rotation errors are the noise itself.
    err = pose_errors(est_R, est_t, gt_R, gt_t)
    assert np.abs(err.rot_deg - 5.0).max() < 1e-9 and err.mte < 1e-9


def test_inverse_matters_direct_tco_alignment_fails() -> None:
    # Sanity check of the docstring's argument: Umeyama on the T_c_o translations cannot
    # remove an object-frame gauge, the camera-in-object alignment removes it exactly.
    from moomins.geometry import umeyama

    rng = np.random.default_rng(8)
    gt_R, gt_t = _gt_scene(30, rng)
    est_R, est_t = _regauged_estimate(gt_R, gt_t, rng, 0.0, 0.0)
    s, R, t = umeyama(est_t, gt_t)
    assert np.linalg.norm(s * est_t @ R.T + t - gt_t, axis=1).mean() > 1.0
    assert pose_errors(est_R, est_t, gt_R, gt_t).mte < 1e-9


def test_invariant_to_gauges_of_both_frames_and_world_scale() -> None:
    rng = np.random.default_rng(9)
    gt_R, gt_t = _gt_scene(25, rng)
    est_R, est_t = _regauged_estimate(gt_R, gt_t, rng, 3.0, 10.0)
    base = pose_errors(est_R, est_t, gt_R, gt_t)
    # A second gauge of the estimate's object frame, without noise: same errors.
    est_R2, est_t2 = _regauged_estimate(est_R, est_t, rng, 0.0, 0.0)
    again = pose_errors(est_R2, est_t2, gt_R, gt_t)
    assert np.allclose(again.rot_deg, base.rot_deg, atol=1e-9) and np.allclose(again.trans, base.trans, atol=1e-8)
    # Scale of the estimate's world (camera-frame translations, SfM units): same errors.
    scaled = pose_errors(est_R, est_t * 0.037, gt_R, gt_t)
    assert np.allclose(scaled.trans, base.trans, atol=1e-8) and np.allclose(scaled.rot_deg, base.rot_deg, atol=1e-9)
    # A rigid re-gauge of the GT object frame changes nothing either; its scale scales the MTE.
    Q = Rotation.random(random_state=10).as_matrix()
    c = np.array([40.0, -5.0, 12.0])
    gt_R2 = gt_R @ Q  # x_gt = Q x' + c  ⇒  T_c_o' = T_c_o · (Q, c)
    gt_t2 = gt_t + np.einsum("jab,b->ja", gt_R, c)
    moved = pose_errors(est_R, est_t, gt_R2, gt_t2)
    assert np.allclose(moved.rot_deg, base.rot_deg, atol=1e-9) and np.allclose(moved.trans, base.trans, atol=1e-8)
    mm_to_m = pose_errors(est_R, est_t, gt_R, gt_t / 1000)
    assert np.allclose(mm_to_m.trans, base.trans / 1000, atol=1e-11)
    assert np.allclose(mm_to_m.rot_deg, base.rot_deg, atol=1e-9)
    # Torch input gives the same numbers.
    as_torch = pose_errors(*(torch.from_numpy(a) for a in (est_R, est_t, gt_R, gt_t)))
    assert np.allclose(as_torch.rot_deg, base.rot_deg, atol=0) and np.allclose(as_torch.trans, base.trans, atol=0)


def test_degenerate_and_bad_input() -> None:
    rng = np.random.default_rng(11)
    gt_R, gt_t = _gt_scene(2, rng)
    with pytest.raises(DegenerateAlignmentError):
        pose_errors(gt_R, gt_t, gt_R, gt_t)
    assert pose_errors(gt_R, gt_t, gt_R, gt_t, align="none").mte == 0.0
    with pytest.raises(ValueError):
        pose_errors(gt_R, gt_t, gt_R[:1], gt_t[:1])
    with pytest.raises(ValueError):
        pose_errors(gt_R, gt_t, gt_R, gt_t, align="sim2")


def _rz(deg: float) -> np.ndarray:
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return S


def test_symmetries_take_the_closest_symmetric_gt() -> None:
    rng = np.random.default_rng(12)
    gt_R, gt_t = _gt_scene(30, rng)
    # The estimate converged to the 120° / 240° equivalents of a 3-fold object for some
    # instances; S has a translation part too (symmetry axis off the model origin).
    S1, S2 = _rz(120.0), _rz(240.0)
    offset = np.array([3.0, -2.0, 0.0])
    for S in (S1, S2):
        S[:3, 3] = offset - S[:3, :3] @ offset  # rotation about the axis through `offset`
    flip = rng.integers(0, 3, 30)
    sym_R, sym_t = gt_R.copy(), gt_t.copy()
    for j, k in enumerate(flip):
        if k:
            S = (S1, S2)[k - 1]
            sym_R[j] = gt_R[j] @ S[:3, :3]
            sym_t[j] = gt_R[j] @ S[:3, 3] + gt_t[j]
    est_R, est_t = _regauged_estimate(sym_R, sym_t, rng, 0.0, 0.0)
    plain = pose_errors(est_R, est_t, gt_R, gt_t)
    assert plain.mre_deg > 10 and plain.symmetry_index is None
    sym = pose_errors(est_R, est_t, gt_R, gt_t, symmetries=[S1, S2])
    assert sym.mre_deg < 1e-8 and sym.mte < 1e-8
    assert np.array_equal(sym.symmetry_index, flip - 1)
    # No symmetric instance: the same as without symmetries.
    noisy_R, noisy_t = _regauged_estimate(gt_R, gt_t, rng, 2.0, 4.0)
    a = pose_errors(noisy_R, noisy_t, gt_R, gt_t, symmetries=[S1, S2])
    b = pose_errors(noisy_R, noisy_t, gt_R, gt_t)
    assert np.allclose(a.rot_deg, b.rot_deg) and np.allclose(a.trans, b.trans)
    assert np.all(a.symmetry_index == -1)
    with pytest.raises(ValueError):
        pose_errors(est_R, est_t, gt_R, gt_t, symmetries=[np.diag([1.0, 1.0, -1.0, 1.0])])


def _turned_about(gt_R: np.ndarray, gt_t: np.ndarray, axis: np.ndarray, offset: np.ndarray,
                  angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_c_o · A_j: each instance turned by angles[j] about the object-frame axis through offset."""
    A = Rotation.from_rotvec(angles[:, None] * axis).as_matrix()
    return gt_R @ A, np.einsum("jab,jb->ja", gt_R, offset - np.einsum("jab,b->ja", A, offset)) + gt_t


def test_a_continuous_symmetry_forgives_any_turn_about_its_axis() -> None:
    rng = np.random.default_rng(3)
    gt_R, gt_t = _gt_scene(25, rng)
    axis, offset = np.array([0.0, 0.6, 0.8]), np.array([4.0, -3.0, 2.0])
    turned_R, turned_t = _turned_about(gt_R, gt_t, axis, offset, rng.uniform(-np.pi, np.pi, 25))
    est_R, est_t = _regauged_estimate(turned_R, turned_t, rng, 0.0, 0.0)
    assert pose_errors(est_R, est_t, gt_R, gt_t).mre_deg > 30
    sym = pose_errors(est_R, est_t, gt_R, gt_t, continuous=[(axis, offset)])
    assert sym.mre_deg < 1e-6 and sym.mte < 1e-6


def test_the_continuous_symmetry_matches_a_dense_sampling_of_its_turns() -> None:
    """The closed-form best turn against 0.05-degree samples of the turn as discrete symmetries
    (an independent brute force through the discrete path), on noisy estimates with a flip."""
    rng = np.random.default_rng(5)
    gt_R, gt_t = _gt_scene(12, rng)
    axis, offset = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 5.0])
    turned_R, turned_t = _turned_about(gt_R, gt_t, axis, offset, rng.uniform(-np.pi, np.pi, 12))
    est_R, est_t = _regauged_estimate(turned_R, turned_t, rng, 3.0, 6.0)
    samples = []
    for degrees in np.arange(0.05, 360.0, 0.05):
        S = np.eye(4)
        S[:3, :3] = Rotation.from_rotvec(np.radians(degrees) * axis).as_matrix()
        S[:3, 3] = offset - S[:3, :3] @ offset
        samples.append(S)
    brute = pose_errors(est_R, est_t, gt_R, gt_t, symmetries=samples)
    exact = pose_errors(est_R, est_t, gt_R, gt_t, continuous=[(axis, offset)])
    assert exact.mre_deg <= brute.mre_deg + 1e-9
    assert brute.mre_deg - exact.mre_deg < 0.03  # half a sample's spacing at most, per instance
    assert np.allclose(exact.rot_deg, brute.rot_deg, atol=0.03)
    # a 0.05-degree turn moves a camera centre 600-900 mm away by up to 0.8 mm, and the alignment with it
    assert np.allclose(exact.trans, brute.trans, atol=1.5)
    # 3 degrees of noise with its turn about the axis forgiven: between 0 and 3 degrees per instance
    assert np.all(exact.rot_deg <= 3.0 + 1e-9) and exact.mre_deg > 0.5


def test_continuous_and_discrete_symmetries_compose() -> None:
    """A cylinder-like part: any turn about z and the flip about x; estimates flipped and turned."""
    rng = np.random.default_rng(8)
    gt_R, gt_t = _gt_scene(20, rng)
    axis, offset = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flipped = rng.integers(0, 2, 20).astype(bool)
    R, t = gt_R.copy(), gt_t.copy()
    R[flipped] = gt_R[flipped] @ flip[:3, :3]
    R, t = _turned_about(R, t, axis, offset, rng.uniform(-np.pi, np.pi, 20))
    est_R, est_t = _regauged_estimate(R, t, rng, 0.0, 0.0)
    only_turns = pose_errors(est_R, est_t, gt_R, gt_t, continuous=[(axis, offset)])
    assert only_turns.mre_deg > 20
    both = pose_errors(est_R, est_t, gt_R, gt_t, symmetries=[flip], continuous=[(axis, offset)])
    assert both.mre_deg < 1e-6 and both.mte < 1e-6
    # the gauge may take the flip itself: then exactly the other instances are flipped
    assert np.array_equal(both.symmetry_index == 0, flipped) or np.array_equal(both.symmetry_index == 0, ~flipped)
    with pytest.raises(ValueError):
        pose_errors(est_R, est_t, gt_R, gt_t, continuous=[(np.zeros(3), offset)])


def test_object_positions_give_the_translation_noise_and_ignore_the_gauge() -> None:
    from moomins.eval.poses import object_position_errors

    rng = np.random.default_rng(21)
    gt_R, gt_t = _gt_scene(30, rng)
    shift = rng.normal(size=(30, 3))
    shift *= 30.0 / np.linalg.norm(shift, axis=1, keepdims=True)  # exactly 30 mm each, as the XYZ protocol
    noisy_t = gt_t + shift
    assert np.allclose(object_position_errors(gt_R, noisy_t, gt_t, (1.0, np.eye(3), np.zeros(3))), 30.0)
    # the same estimate seen through a Sim(3) gauge of its object frame: x_gt = sigma Q y + c
    sigma, Q, c = 0.02, Rotation.random(random_state=rng).as_matrix(), np.array([12.0, -40.0, 7.0])
    # y = Q^T (x - c) / sigma, so T_c_o,est = (R Q sigma, (t + R c) / sigma) in the estimate's units
    R_g, t_g = gt_R @ Q * 1.0, (noisy_t + np.einsum("jab,b->ja", gt_R, c)) / sigma
    assert np.allclose(object_position_errors(R_g, t_g, gt_t, (sigma, Q, c)), 30.0)
    # with the fitted alignment of pose_errors: 5-degree rotations no longer count (evo's MTE grows with them)
    turned_R = gt_R @ Rotation.from_rotvec(np.radians(5.0) * Rotation.random(30, random_state=rng).as_rotvec()
                                          / np.linalg.norm(Rotation.random(30, random_state=rng).as_rotvec(), axis=1,
                                                           keepdims=True)).as_matrix()
    errors = pose_errors(turned_R, gt_t, gt_R, gt_t)
    assert errors.mte > 30.0  # 5 degrees at 600-900 mm move the camera centres by ~50-80 mm
    assert object_position_errors(turned_R, gt_t, gt_t, errors.alignment).mean() < 0.2 * errors.mte


def test_the_position_gauge_is_fitted_to_the_positions_not_to_the_camera_centres() -> None:
    """8 instances turned by 3 degrees, positions exact: evo's camera-centre alignment puts the
    object origin off by |t| x the rotation errors, the position gauge finds it again."""
    from moomins.eval.poses import object_position_errors, position_alignment

    rng = np.random.default_rng(5)
    gt_R, gt_t = _gt_scene(8, rng)
    axes = Rotation.random(8, random_state=rng).as_rotvec()
    unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    turned_R = gt_R @ Rotation.from_rotvec(np.radians(3.0) * unit).as_matrix()
    # the estimate in a gauge of its own: x_gt = sigma Q y + c
    sigma, Q, c = 0.5, Rotation.random(random_state=rng).as_matrix(), np.array([3.0, -9.0, 4.0])
    R_g, t_g = turned_R @ Q, (gt_t + np.einsum("jab,b->ja", turned_R, c)) / sigma
    errors = pose_errors(R_g, t_g, gt_R, gt_t)
    lever = object_position_errors(R_g, t_g, gt_t, errors.alignment).mean()
    gauge = position_alignment(R_g, t_g, gt_t, errors.alignment)
    fitted = object_position_errors(R_g, t_g, gt_t, gauge)
    assert lever > 1.0  # mm: the camera-centre alignment's origin
    assert fitted.max() < 1e-6 and abs(gauge[0] - sigma) < 1e-9  # (c is under the fitted Q, not the gauge's own)
    # brute force: no other origin or scale (same rotation) gives smaller squared position errors
    def cost(sc):  # noqa: ANN001, ANN202
        return (object_position_errors(R_g, t_g, gt_t, (sc[0], gauge[1], sc[1:])) ** 2).sum()
    base = np.array([gauge[0], *gauge[2]])
    for _ in range(50):
        assert cost(base) <= cost(base + rng.normal(scale=[1e-3, 0.1, 0.1, 0.1])) + 1e-12
