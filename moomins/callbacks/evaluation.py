"""Evaluation during a run: at the start (the paper's "Init" columns), every K steps, at the end.

Pose errors are evo's APE after a Sim(3) alignment of camera-in-object poses
(``moomins.eval.poses``); estimated instances are matched to ground-truth ones by mask IoU
(``moomins.eval.correspondence``), the paper's rule. Instances removed by robust instance
removal keep their per-instance errors (computed with the alignment of the active ones) but do
not enter MRE/MTE. The mesh and its Chamfer distance are computed where a ``mesh_evaluator``
is given (at the start and the end only: it is expensive).
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Optional

import lightning as L
import numpy as np
import torch

from moomins.eval.correspondence import match_by_iou
from moomins.eval.poses import errors_under_alignment, pose_errors
from moomins.geometry import DegenerateAlignmentError
from moomins.scene import MultiInstanceScene

log = logging.getLogger("moomins")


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

    def __init__(self, scene: MultiInstanceScene, reference: Optional[MultiInstanceScene] = None,
                 symmetries: Optional[list[np.ndarray]] = None) -> None:
        self.reference = reference if reference is not None else scene
        self.gt_index = match_to_reference(scene, reference)
        self.symmetries = symmetries

    @property
    def available(self) -> bool:
        return self.gt_index is not None

    def __call__(self, R: np.ndarray, t: np.ndarray, active: np.ndarray) -> Optional[dict[str, Any]]:
        if self.gt_index is None:
            return None
        use = active & (self.gt_index >= 0)
        if use.sum() < 3:
            log.warning("pose evaluation skipped: fewer than 3 matched active instances")
            return None
        gt_R = self.reference.gt_R[self.gt_index[use]]
        gt_t = self.reference.gt_t[self.gt_index[use]]
        try:
            errors = pose_errors(R[use], t[use], gt_R, gt_t, align="sim3", symmetries=self.symmetries)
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
        return {"mre_deg": errors.mre_deg, "mte": errors.mte, "re_deg": re, "te": te,
                "alignment": errors.alignment}


class EvaluationCallback(L.Callback):
    """Evaluate at the start, every ``every_n_steps`` (0: never in between) and at the end."""

    def __init__(self, evaluator: PoseEvaluator, every_n_steps: int = 0,
                 mesh_evaluator: Optional[Callable[[Any, str], dict[str, Any]]] = None) -> None:
        self.evaluator = evaluator
        self.every_n_steps = int(every_n_steps)
        self.mesh_evaluator = mesh_evaluator
        self.results: dict[str, Optional[dict[str, Any]]] = {"init": None, "final": None}
        self.alignment: Optional[tuple] = None

    def evaluate(self, system: Any, stage: str) -> Optional[dict[str, Any]]:
        with torch.no_grad():
            R, t = system.poses.matrices()
        active = system.poses.active.detach().cpu().numpy()
        result = self.evaluator(R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy(), active)
        if result is not None:
            self.alignment = result["alignment"]
        if self.mesh_evaluator is not None and stage in ("init", "final"):
            result = dict(result or {})
            result.update(self.mesh_evaluator(system, stage, self.alignment))
        return result

    def _log(self, system: Any, result: Optional[dict[str, Any]], prefix: str) -> None:
        if not result:
            return
        for key in ("mre_deg", "mte", "chamfer"):
            value = result.get(key)
            if value is not None and system.logger is not None:
                system.logger.log_metrics({f"{prefix}/{key}": float(value)}, step=int(system.global_step))
        if result.get("mre_deg") is not None:
            system.progress_mre = float(result["mre_deg"])

    def state_dict(self) -> dict[str, Any]:
        # A resumed run keeps the "Init" of the run it resumes, not the poses at the checkpoint.
        # Plain numbers only: checkpoints are loaded with torch.load(weights_only=True).
        init = self.results.get("init") or {}
        return {"init": {k: (None if v is None else float(v)) for k, v in init.items()
                         if v is None or isinstance(v, (int, float, np.floating, np.integer))}}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict.get("init"):
            self.results["init"] = dict(state_dict["init"])

    def on_train_start(self, trainer: L.Trainer, system: Any) -> None:
        if self.results["init"] is not None and int(trainer.global_step) > 0:
            log.info("resumed at step %d: Init metrics are the checkpoint's (MRE %.3f deg)",
                     int(trainer.global_step), self.results["init"].get("mre_deg") or float("nan"))
            return
        self.results["init"] = self.evaluate(system, "init")
        self._log(system, self.results["init"], "eval_init")
        if self.results["init"]:
            log.info("init: MRE %.3f deg, MTE %.3f", self.results["init"]["mre_deg"], self.results["init"]["mte"])

    def on_train_batch_end(self, trainer: L.Trainer, system: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
        step = int(trainer.global_step)
        if self.every_n_steps > 0 and step % self.every_n_steps == 0 and step < trainer.max_steps:
            self._log(system, self.evaluate(system, "periodic"), "eval")

    def on_train_end(self, trainer: L.Trainer, system: Any) -> None:
        self.results["final"] = self.evaluate(system, "final")
        self._log(system, self.results["final"], "eval")
        if self.results["final"]:
            log.info("final: MRE %.3f deg, MTE %.3f", self.results["final"]["mre_deg"], self.results["final"]["mte"])
