"""Lightning callbacks of a MooMIns run: evaluation (and, with their issues, density control,
robust instance removal and image logging), built from the ``callbacks`` config group."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import lightning as L
from omegaconf import DictConfig

from moomins.callbacks.evaluation import EvaluationCallback, PoseEvaluator
from moomins.scene import MultiInstanceScene


def build_callbacks(cfg: DictConfig, scene: MultiInstanceScene, init: Any, out_dir: Path,
                    reference: Optional[MultiInstanceScene] = None) -> list[L.Callback]:
    """The callbacks the config asks for, evaluation first (it records the "Init" state)."""
    callbacks_cfg = cfg.get("callbacks") or {}
    evaluation_cfg = callbacks_cfg.get("evaluation") or {}
    evaluator = PoseEvaluator(scene, reference)
    callbacks: list[L.Callback] = [
        EvaluationCallback(evaluator, every_n_steps=int(evaluation_cfg.get("every_n_steps", 0)))
    ]
    return callbacks


__all__ = ["build_callbacks", "EvaluationCallback", "PoseEvaluator"]
