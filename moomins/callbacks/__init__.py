"""Lightning callbacks of a MooMIns run — evaluation, multi-instance density control, robust
instance removal, image logging and the progress bar — built from the ``callbacks`` config group."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import lightning as L
from omegaconf import DictConfig, OmegaConf

from moomins.callbacks.density import DensityControl, density_config
from moomins.callbacks.evaluation import EvaluationCallback, PoseEvaluator
from moomins.callbacks.image_logging import ImageLogging, MooMInsProgressBar
from moomins.callbacks.instance_removal import InstanceRemoval, removal_config
from moomins.callbacks.mesh_eval import MeshEvaluator, mesh_options
from moomins.scene import MultiInstanceScene


def _plain(node: Any) -> dict:
    if node is None:
        return {}
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)
    return dict(node)


def build_callbacks(cfg: DictConfig, scene: MultiInstanceScene, init: Any, out_dir: Path,
                    reference: Optional[MultiInstanceScene] = None) -> list[L.Callback]:
    """The callbacks the config asks for, evaluation first (it records the "Init" state).

    Order matters at the end of every step: evaluation, then density control (it changes N),
    robust instance removal, image logging; at the end of training the evaluation's "final"
    mesh exists before image logging writes it.
    """
    callbacks_cfg = cfg.get("callbacks") or {}
    max_steps = int(cfg.trainer.max_steps)
    seed = int(cfg.get("seed", 0))

    evaluation_cfg = callbacks_cfg.get("evaluation") or {}
    mesh_cfg = _plain(callbacks_cfg.get("mesh_eval"))
    mesh_evaluator = None
    if mesh_cfg.get("enabled", False):
        gt_mesh = (reference if reference is not None else scene).mesh
        mesh_evaluator = MeshEvaluator(out_dir, gt_mesh=gt_mesh, options=mesh_options(mesh_cfg.get("mesh")),
                                       stages=tuple(mesh_cfg.get("stages", ("init", "final"))),
                                       icp=bool(mesh_cfg.get("icp", True)),
                                       opaque_init=bool(mesh_cfg.get("opaque_init", True)),
                                       icp_scale_range=tuple(mesh_cfg.get("icp_scale_range", (0.5, 2.0))))
    evaluator = PoseEvaluator(scene, reference)
    callbacks: list[L.Callback] = [
        EvaluationCallback(evaluator, every_n_steps=int(evaluation_cfg.get("every_n_steps", 0)),
                           mesh_evaluator=mesh_evaluator)
    ]

    adc_cfg = _plain(callbacks_cfg.get("adc"))
    if adc_cfg:
        config = density_config(adc_cfg, seed=seed)
        if config.mode != "off":
            # ADC's clock starts when the model releases the surfels' shape (model.
            # shape_start_fraction): its 2DGS schedule is scaled to the steps that remain.
            from moomins.pipeline import shape_start_step

            callbacks.append(DensityControl(config, max(max_steps - shape_start_step(cfg.model, max_steps), 1)))

    removal_cfg = _plain(callbacks_cfg.get("instance_removal"))
    if removal_cfg and removal_cfg.get("enabled", True):
        callbacks.append(InstanceRemoval(removal_config(removal_cfg), max_steps, scene.image, scene.visible_masks,
                                         scene.amodal_masks, instance_ids=list(scene.instance_ids)))

    images_cfg = _plain(callbacks_cfg.get("image_logging"))
    if images_cfg and images_cfg.get("enabled", True):
        callbacks.append(ImageLogging(scene.image, scene.visible_masks, scene.amodal_masks,
                                      every_n_steps=int(images_cfg.get("every_n_steps", 500)),
                                      mesh_source=mesh_evaluator, log_mesh=bool(images_cfg.get("log_mesh", True))))

    # Lightning refuses a progress bar callback when the trainer's bar is disabled.
    trainer_cfg = cfg.get("trainer") or {}
    if callbacks_cfg.get("progress_bar", False) and trainer_cfg.get("enable_progress_bar", True):
        callbacks.append(MooMInsProgressBar())
    return callbacks


__all__ = ["build_callbacks", "EvaluationCallback", "PoseEvaluator", "DensityControl", "InstanceRemoval",
           "MeshEvaluator", "ImageLogging", "MooMInsProgressBar"]
