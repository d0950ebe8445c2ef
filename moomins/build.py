"""Build what a run needs from the composed config and a loaded scene: the schedule, the system
(surfels, poses and illumination from the initialisation, with its strategies and
re-initialisers), the datamodule and the callbacks.

Each config group arrives as its typed schema (:func:`moomins.configs.store.to_schema`), so the
builders never supply a default of their own. :mod:`moomins.pipeline` runs what is built here.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import lightning as L
import numpy as np
import torch
from omegaconf import DictConfig

from moomins.callbacks import EvaluationCallback, ImageLogging, MeshEvaluator, MooMInsProgressBar, PoseEvaluator
from moomins.callbacks.checkpoint import RunCheckpoint
from moomins.configs.callbacks import CallbacksConfig
from moomins.configs.model import ModelConfig, SurfelConfig
from moomins.configs.store import to_schema
from moomins.datamodules.multi_instance import InstanceDropoutDataset, MultiInstanceDataModule
from moomins.errors import ConfigError
from moomins.init.base import Initialisation
from moomins.init.priors.mask_centring import centre_translations_on_masks
from moomins.models.compose import compose_instances
from moomins.models.illumination import Illumination
from moomins.models.poses import InstancePoses
from moomins.models.reinitialisers import AlbedoPainter, HullBuilder
from moomins.models.surfels import CanonicalSurfels
from moomins.models.system import MooMInsSystem
from moomins.rasterizers import resolve_name
from moomins.registry import SURFEL_INITIALISERS
from moomins.scene import MultiInstanceScene
from moomins.schedule import Schedule
from moomins.strategy.density import DensityStrategy
from moomins.strategy.depth_search import DepthSearchStrategy
from moomins.strategy.recovery import PoseRecovery
from moomins.strategy.removal import RemovalStrategy

log = logging.getLogger("moomins")


def model_config(cfg: DictConfig) -> ModelConfig:
    """``cfg.model`` as its schema."""
    return to_schema(cfg.model, ModelConfig, "model")


def callbacks_config(cfg: DictConfig) -> CallbacksConfig:
    """``cfg.callbacks`` as its schema."""
    return to_schema(cfg.callbacks, CallbacksConfig, "callbacks")


def typical_instance_size_px(scene: MultiInstanceScene) -> float:
    """Median sqrt(visible area) of the instances: how big an object looks in the image."""
    if scene.J == 0:
        return 0.0
    return float(np.median(np.sqrt(scene.visible_masks.reshape(scene.J, -1).sum(1))))


def build_schedule(model: ModelConfig, callbacks: CallbacksConfig, max_steps: int,
                   scene: MultiInstanceScene) -> Schedule:
    """The run's schedule from ``model``, ``callbacks.adc``, ``callbacks.instance_removal``,
    ``callbacks.depth_search`` and ``trainer.max_steps``."""
    return Schedule.build(model, callbacks.adc, callbacks.instance_removal, max_steps, typical_instance_size_px(scene),
                          callbacks.depth_search)


def build_surfels(init: Initialisation, surfel_cfg: SurfelConfig, channels: int, seed: int) -> CanonicalSurfels:
    """The initial canonical surfels of the initialisation's geometry (a sphere or a point cloud)."""
    if init.geometry == "sphere":
        center = torch.as_tensor(init.center if init.center is not None else np.zeros(3)).float()
        return SURFEL_INITIALISERS.get("sphere")(
            radius=float(init.radius), count=int(surfel_cfg.count), channels=channels,
            albedo=float(surfel_cfg.albedo), opacity=float(surfel_cfg.opacity),
            roughness=float(surfel_cfg.roughness), center=center,
        )
    if init.geometry == "points":
        return SURFEL_INITIALISERS.get("points")(
            points=init.points, colours=init.colours, channels=channels,
            opacity=float(surfel_cfg.opacity), roughness=float(surfel_cfg.roughness), seed=seed,
        )
    raise ConfigError(f"unknown initial geometry {init.geometry!r} (expected sphere or points)")


def centred_translations(init: Initialisation, scene: MultiInstanceScene) -> np.ndarray:
    """The initial translations moved parallel to the image plane onto the masks' centroids
    (:mod:`moomins.init.priors.mask_centring`); the amodal masks where the scene has them."""
    if init.geometry == "points" and init.points is not None and len(init.points):
        centre = np.asarray(init.points, float).mean(0)
    else:
        centre = np.zeros(3) if init.center is None else np.asarray(init.center, float)
    # a scene without amodal masks carries a copy of the visible ones
    amodal = None if np.array_equal(scene.amodal_masks, scene.visible_masks) else scene.amodal_masks
    centring = centre_translations_on_masks(init.R, init.t, scene.K, centre, scene.visible_masks, amodal)
    moved = centring.shift_px[centring.used]
    log.info("translations centred on the %s masks: %d of %d instances moved, median %.1f px, max %.1f px",
             "visible" if amodal is None else "amodal", int(centring.used.sum()), len(init.t),
             float(np.median(moved)) if moved.size else 0.0, float(moved.max()) if moved.size else 0.0)
    return centring.t


def build_system(cfg: DictConfig, scene: MultiInstanceScene, init: Initialisation) -> MooMInsSystem:
    """Surfels, poses and illumination from the initialisation; probes in the box of G_multi."""
    seed = int(cfg.seed)
    model = model_config(cfg)
    callbacks = callbacks_config(cfg)
    schedule = build_schedule(model, callbacks, int(cfg.trainer.max_steps), scene)
    surfels = build_surfels(init, model.surfels, scene.channels, seed)
    t = centred_translations(init, scene) if model.centre_on_masks else init.t
    poses = InstancePoses(torch.as_tensor(init.R).float(), torch.as_tensor(t).float())
    hull = model.surfels.geometry == "hull"
    painter = None
    if model.surfels.albedo_init == "project" or hull:
        painter = AlbedoPainter(scene)
        painter.paint(surfels, poses)
    illumination = Illumination(**vars(model.illumination))
    with torch.no_grad():
        R, t = poses.matrices()
        placed = compose_instances(surfels.activated(), R, t, torch.arange(poses.J))
        generator = torch.Generator().manual_seed(seed + 5)
        illumination.reset_probe_positions(placed.means.min(0).values, placed.means.max(0).values, generator)
    return MooMInsSystem(
        surfels, poses, illumination, torch.as_tensor(scene.K).float(), scene.width, scene.height,
        config=model, schedule=schedule, rasterizer=resolve_name(str(cfg.rasterizer.name)), seed=seed,
        density=DensityStrategy(callbacks.adc, seed) if schedule.density is not None else None,
        removal=RemovalStrategy(callbacks.instance_removal, scene.image, scene.visible_masks, scene.amodal_masks,
                                instance_ids=list(scene.instance_ids)) if callbacks.instance_removal.enabled else None,
        depth_search=DepthSearchStrategy(callbacks.depth_search, scene.image, scene.visible_masks, scene.amodal_masks,
                                         typical_instance_size_px(scene)) if schedule.depth_search_steps else None,
        recovery=PoseRecovery(callbacks.pose_recovery, scene.image, scene.visible_masks, scene.K)
        if callbacks.pose_recovery.enabled and callbacks.instance_removal.enabled else None,
        # new surfels, or poses that the coarse phase moved: paint again when it ends
        painter=painter if painter is not None and (hull or schedule.translation_only) else None,
        hull=HullBuilder(scene, model.surfels, seed) if hull else None,
    )


def build_datamodule(cfg: DictConfig, scene: MultiInstanceScene, system: MooMInsSystem) -> MultiInstanceDataModule:
    """One item per step of the system's schedule; removed instances are never kept again."""
    model = system.config
    return MultiInstanceDataModule(InstanceDropoutDataset(
        scene, steps=system.schedule.max_steps, instance_dropout=model.instance_dropout,
        background=model.background, seed=int(cfg.seed), mask_band_px=model.mask_band_px,
        active=lambda: system.poses.active,
    ))


def build_callbacks(cfg: DictConfig, scene: MultiInstanceScene, out_dir: Path,
                    reference: Optional[MultiInstanceScene] = None) -> list[L.Callback]:
    """The callbacks the config asks for, evaluation first: it records the "Init" state, and at the
    end of training its "final" mesh exists before image logging writes it; last the run's
    checkpoint (``checkpoint_every``)."""
    config = callbacks_config(cfg)
    mesh_evaluator = None
    if config.mesh_eval.enabled:
        gt_mesh = (reference if reference is not None else scene).mesh
        mesh_evaluator = MeshEvaluator(out_dir, gt_mesh, config.mesh_eval)
    evaluation = EvaluationCallback(PoseEvaluator(scene, reference), config.evaluation.every_n_steps,
                                    mesh_evaluator=mesh_evaluator)
    callbacks: list[L.Callback] = [evaluation]
    images = config.image_logging
    if images.enabled:
        callbacks.append(ImageLogging(scene.image, scene.visible_masks, scene.amodal_masks, images.every_n_steps,
                                      mesh_source=mesh_evaluator, log_mesh=images.log_mesh))
    # Lightning refuses a progress bar callback when the trainer's bar is disabled.
    if config.progress_bar and bool(cfg.trainer.enable_progress_bar):
        callbacks.append(MooMInsProgressBar(evaluation, refresh_rate=int(cfg.trainer.log_every_n_steps)))
    callbacks.append(RunCheckpoint(out_dir, int(cfg.checkpoint_every)))
    return callbacks


__all__ = ["build_system", "build_datamodule", "build_callbacks", "build_schedule", "build_surfels",
           "typical_instance_size_px", "model_config", "callbacks_config"]
