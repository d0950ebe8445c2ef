"""The run's evaluation reports evo's MRE / MTE and, beside them, the errors with the object's
symmetries from the scene (a bushing turned about its axis is not wrong)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from moomins.callbacks.evaluation import PoseEvaluator, StageResult
from moomins.scene import ContinuousSymmetry, MultiInstanceScene


def _scene(continuous: list[ContinuousSymmetry], J: int = 8) -> MultiInstanceScene:
    rng = np.random.default_rng(0)
    H, W = 60, 80
    visible = np.zeros((J, H, W), bool)
    for j in range(J):
        visible[j, 5 + 6 * j: 9 + 6 * j, 10:20] = True
    t = np.c_[rng.uniform(-100, 100, J), rng.uniform(-80, 80, J), rng.uniform(600, 900, J)]
    K = np.array([[500.0, 0, 40], [0, 500.0, 30], [0, 0, 1]])
    return MultiInstanceScene(image=np.zeros((H, W, 3), np.float32), K=K, visible_masks=visible,
                              gt_R=Rotation.random(J, random_state=rng).as_matrix(), gt_t=t, diameter=40.0,
                              units="mm", continuous_symmetries=continuous)


def test_a_turn_about_the_axis_counts_only_in_evos_numbers() -> None:
    axis = np.array([0.0, 0.0, 1.0])
    scene = _scene([ContinuousSymmetry(axis=axis, offset=np.zeros(3))])
    turns = Rotation.from_rotvec(np.radians(np.linspace(-40, 40, scene.J))[:, None] * axis).as_matrix()
    R, t = scene.gt_R @ turns, scene.gt_t.copy()  # each instance turned about its own axis
    metrics = PoseEvaluator(scene)(R, t, np.ones(scene.J, bool))
    assert metrics.mre_deg > 10 and metrics.mte > 50
    assert metrics.mre_sym_deg < 1e-6 and metrics.mte_sym < 1e-6
    values = StageResult(metrics).scalars()
    assert values["mre_sym_deg"] == metrics.mre_sym_deg and values["mre_deg"] == metrics.mre_deg
    restored = StageResult.from_dict(StageResult(metrics).to_dict())  # a checkpoint's "init" keeps both
    assert restored.poses.mre_sym_deg == metrics.mre_sym_deg


def test_without_symmetries_both_are_evos() -> None:
    scene = _scene([])
    noise = Rotation.from_rotvec(np.radians(3.0) * Rotation.random(scene.J, random_state=1).as_rotvec()
                                 / np.linalg.norm(Rotation.random(scene.J, random_state=1).as_rotvec(), axis=1,
                                                  keepdims=True)).as_matrix()
    metrics = PoseEvaluator(scene)(scene.gt_R @ noise, scene.gt_t + 5.0, np.ones(scene.J, bool))
    assert metrics.mre_deg > 1 and metrics.mre_sym_deg == metrics.mre_deg and metrics.mte_sym == metrics.mte


def test_the_object_positions_error_is_the_translation_noise() -> None:
    scene = _scene([])
    shift = np.random.default_rng(2).normal(size=(scene.J, 3))
    shift *= 30.0 / np.linalg.norm(shift, axis=1, keepdims=True)
    metrics = PoseEvaluator(scene)(scene.gt_R.copy(), scene.gt_t + shift, np.ones(scene.J, bool))
    # the Sim(3) fitted on 8 noisy camera centres takes a little of the 30 mm; never adds to it much
    assert 20.0 < metrics.mte_obj <= 31.0
    assert StageResult.from_dict(StageResult(metrics).to_dict()).poses.mte_obj == metrics.mte_obj
