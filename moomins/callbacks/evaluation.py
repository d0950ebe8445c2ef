"""Evaluation during a run: at the start (the paper's "Init" columns), every K steps, at the end.

Pose errors are evo's APE after a Sim(3) alignment of camera-in-object poses
(``moomins.eval.poses``); estimated instances are matched to ground-truth ones by mask IoU
(``moomins.eval.correspondence``), the paper's rule. Beside evo's numbers (what the paper
reports), each stage has MRE / MTE with the object's symmetries from the scene's models_info
(``mre_sym_deg``, ``mte_sym``: the GT of each instance may be any symmetric equivalent, BOP's
practice; equal to evo's for an object without symmetries). An axially symmetric part's turn
about its axis is invisible in any photo, so only the symmetric numbers can reach zero there.
And ``mte_obj``: the mean distance between each instance's object position in the camera frame and
the truth's (:func:`moomins.eval.poses.object_position_errors`), with the alignment's rotation and
the object frame's scale and origin fitted to the positions (:func:`~moomins.eval.poses.position_alignment`:
the camera-centre alignment's origin holds |t| x the rotation errors). evo's MTE
measures camera centres in the object frames, which move by |t| x the rotation error (about 21 mm
per degree at 1.2 m); the paper's XYZ table (Init MTE exactly 30.00 mm under 5-degree rotation
noise, 0.75 mm at 0.46 degrees) can only be this object-position error.
Instances removed by robust instance
removal keep their per-instance errors (computed with the alignment of the active ones) but do
not enter MRE/MTE. The mesh and its Chamfer distance are computed where a ``mesh_evaluator``
is given (at the start and the end only: it is expensive). A scene without ground truth is a
normal case: no error metrics, the meshes are still made.

Results are typed: each stage gives a :class:`StageResult` (its :class:`PoseMetrics`, None
without ground truth, and its :class:`~moomins.callbacks.mesh_eval.MeshMeasurement`, None
without a mesh); ``finish_run`` writes metrics.json from them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Optional

import lightning as L
import numpy as np
import torch

from moomins.callbacks.mesh_eval import MeshEvaluator, MeshMeasurement
from moomins.eval.correspondence import match_by_iou
from moomins.eval.poses import errors_under_alignment, object_position_errors, pose_errors, position_alignment
from moomins.geometry import DegenerateAlignmentError
from moomins.scene import MultiInstanceScene

if TYPE_CHECKING:
    from moomins.models.system import MooMInsSystem

log = logging.getLogger("moomins")


@dataclass
class PoseMetrics:
    """MRE / MTE over the matched active instances, after the Sim(3) alignment onto the GT."""

    mre_deg: float
    mte: float
    re_deg: Optional[np.ndarray] = None  # (J,) every matched instance's error (NaN: unmatched); None when restored
    te: Optional[np.ndarray] = None
    alignment: Optional[tuple] = None  # (s, R, t): estimated object frame -> GT object frame
    mre_sym_deg: Optional[float] = None  # the same with the object's symmetries (module docstring)
    mte_sym: Optional[float] = None
    mte_obj: Optional[float] = None  # the object positions' error in the camera frame (module docstring)


@dataclass
class StageResult:
    """One evaluation: the pose errors (None: no ground truth, or too few matched instances) and the mesh."""

    poses: Optional[PoseMetrics] = None
    mesh: Optional[MeshMeasurement] = None

    def scalars(self) -> dict[str, Optional[float]]:
        """The numbers metrics.json reports per stage (None: not computed)."""
        p, m = self.poses, self.mesh
        return {"mre_deg": None if p is None else p.mre_deg, "mte": None if p is None else p.mte,
                "mre_sym_deg": None if p is None else p.mre_sym_deg, "mte_sym": None if p is None else p.mte_sym,
                "mte_obj": None if p is None else p.mte_obj,
                "chamfer": None if m is None else m.chamfer,
                "chamfer_est_to_gt": None if m is None else m.chamfer_est_to_gt,
                "chamfer_gt_to_est": None if m is None else m.chamfer_gt_to_est}

    def to_dict(self) -> dict[str, Any]:
        """Plain numbers (checkpoints are loaded with torch.load(weights_only=True))."""
        poses = None if self.poses is None else {
            key: None if getattr(self.poses, key) is None else float(getattr(self.poses, key))
            for key in ("mre_deg", "mte", "mre_sym_deg", "mte_sym", "mte_obj")}
        return {"poses": poses, "mesh": None if self.mesh is None else dict(vars(self.mesh))}

    @staticmethod
    def from_dict(values: dict[str, Any]) -> "StageResult":
        poses, mesh = values.get("poses"), values.get("mesh")
        return StageResult(None if poses is None else PoseMetrics(**poses),
                           None if mesh is None else MeshMeasurement(**mesh))


def match_to_reference(scene: MultiInstanceScene, reference: Optional[MultiInstanceScene]) -> Optional[np.ndarray]:
    """(J,) index of each scene instance's GT instance in ``reference`` (−1: none), or None
    when there is no ground truth. The scene's own GT (masks = GT masks) is the identity."""
    if reference is None:
        if scene.gt_R is None:
            return None
        return np.arange(scene.J)
    if reference.gt_R is None:
        return None
    gt_index, _ = match_by_iou(scene.visible_masks, reference.visible_masks)
    return np.asarray(gt_index, dtype=np.int64)


class PoseEvaluator:
    """MRE / MTE of the current poses against the ground truth (None without GT)."""

    def __init__(self, scene: MultiInstanceScene, reference: Optional[MultiInstanceScene] = None) -> None:
        self.reference = reference if reference is not None else scene
        self.gt_index = match_to_reference(scene, reference)
        self.symmetries = [np.asarray(S, dtype=np.float64) for S in self.reference.symmetries] or None
        self.continuous = [(np.asarray(c.axis, dtype=np.float64), np.asarray(c.offset, dtype=np.float64))
                           for c in self.reference.continuous_symmetries] or None

    @property
    def available(self) -> bool:
        return self.gt_index is not None

    def __call__(self, R: np.ndarray, t: np.ndarray, active: np.ndarray) -> Optional[PoseMetrics]:
        if self.gt_index is None:
            return None
        use = active & (self.gt_index >= 0)
        if use.sum() < 3:
            log.warning("pose evaluation skipped: fewer than 3 matched active instances")
            return None
        gt_R = self.reference.gt_R[self.gt_index[use]]
        gt_t = self.reference.gt_t[self.gt_index[use]]
        try:
            errors = pose_errors(R[use], t[use], gt_R, gt_t, align="sim3")
            symmetric = errors if self.symmetries is None and self.continuous is None else pose_errors(
                R[use], t[use], gt_R, gt_t, align="sim3", symmetries=self.symmetries, continuous=self.continuous)
        except DegenerateAlignmentError as error:
            log.warning("pose evaluation skipped: %s", error)
            return None
        # Per-instance errors of every matched instance, removed ones included, with the
        # alignment fitted on the active ones.
        matched = self.gt_index >= 0
        per_all = errors_under_alignment(R[matched], t[matched], self.reference.gt_R[self.gt_index[matched]],
                                         self.reference.gt_t[self.gt_index[matched]], errors.alignment)
        re = np.full(len(R), np.nan)
        te = np.full(len(R), np.nan)
        re[matched], te[matched] = per_all
        gauge = position_alignment(R[use], t[use], gt_t, errors.alignment)
        placed = float(object_position_errors(R[use], t[use], gt_t, gauge).mean())
        return PoseMetrics(errors.mre_deg, errors.mte, re, te, errors.alignment, symmetric.mre_deg, symmetric.mte,
                           placed)


class EvaluationCallback(L.Callback):
    """Evaluate at the start, every ``every_n_steps`` (0: never in between) and at the end."""

    def __init__(self, evaluator: PoseEvaluator, every_n_steps: int,
                 mesh_evaluator: Optional[MeshEvaluator] = None) -> None:
        self.evaluator = evaluator
        self.every_n_steps = int(every_n_steps)
        self.mesh_evaluator = mesh_evaluator
        self.results: dict[str, Optional[StageResult]] = {"init": None, "final": None}
        self.alignment: Optional[tuple] = None
        self.latest_mre: Optional[float] = None  # the last MRE measured (the progress bar shows it)

    def evaluate(self, system: "MooMInsSystem", stage: str) -> StageResult:
        with torch.no_grad():
            R, t = system.poses.matrices()
        active = system.poses.active.detach().cpu().numpy()
        poses = self.evaluator(R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy(), active)
        if poses is not None:
            self.alignment = poses.alignment
        mesh = None
        if self.mesh_evaluator is not None and stage in ("init", "final"):
            mesh = self.mesh_evaluator(system, stage, self.alignment)
            if mesh is not None:
                system.log_scalars(mesh.scalars(stage), int(system.global_step))
        return StageResult(poses, mesh)

    def _log(self, system: "MooMInsSystem", result: StageResult, prefix: str) -> None:
        values = result.scalars()
        keys = ("mre_deg", "mte", "mre_sym_deg", "mte_obj", "chamfer")
        system.log_scalars({f"{prefix}/{key}": float(values[key]) for key in keys if values[key] is not None},
                           int(system.global_step))
        if result.poses is not None:
            self.latest_mre = float(result.poses.mre_deg)

    def state_dict(self) -> dict[str, Any]:
        # A resumed run keeps the "Init" of the run it resumes, not the poses at the checkpoint.
        init = self.results.get("init")
        return {"init": None if init is None else init.to_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict.get("init") is not None:
            self.results["init"] = StageResult.from_dict(state_dict["init"])

    def on_train_start(self, trainer: L.Trainer, system: "MooMInsSystem") -> None:
        init = self.results["init"]
        if init is not None and int(trainer.global_step) > 0:
            mre = init.poses.mre_deg if init.poses is not None else float("nan")
            log.info("resumed at step %d: Init metrics are the checkpoint's (MRE %.3f deg)",
                     int(trainer.global_step), mre)
            return
        self.results["init"] = init = self.evaluate(system, "init")
        self._log(system, init, "eval_init")
        _report("init", init, self.evaluator.available)

    def on_train_batch_end(self, trainer: L.Trainer, system: "MooMInsSystem", outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        step = int(trainer.global_step)
        if self.every_n_steps > 0 and step % self.every_n_steps == 0 and step < trainer.max_steps:
            self._log(system, self.evaluate(system, "periodic"), "eval")

    def on_train_end(self, trainer: L.Trainer, system: "MooMInsSystem") -> None:
        self.results["final"] = final = self.evaluate(system, "final")
        self._log(system, final, "eval")
        _report("final", final, self.evaluator.available)


def _report(stage: str, result: StageResult, has_gt: bool) -> None:
    if result.poses is not None:
        p = result.poses
        log.info("%s: MRE %.3f deg, MTE %.3f (with the object's symmetries: %.3f deg, %.3f; object positions: %.3f)",
                 stage, p.mre_deg, p.mte, float("nan") if p.mre_sym_deg is None else p.mre_sym_deg,
                 float("nan") if p.mte_sym is None else p.mte_sym, float("nan") if p.mte_obj is None else p.mte_obj)
    elif not has_gt:
        log.info("%s: no ground truth: poses and mesh only", stage)


__all__ = ["EvaluationCallback", "PoseEvaluator", "PoseMetrics", "StageResult", "match_to_reference"]
