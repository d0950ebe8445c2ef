"""Build everything a run needs from the config and a loaded scene, fit, write the outputs.

``train_scene`` is what ``python -m moomins.train`` runs after loading the scene; tests call it
directly. The run directory is finished only when ``metrics.json`` is written, last, with
``"status": "finished"``; until then a ``RUNNING`` marker says the directory is incomplete.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Optional

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from moomins.datamodules.multi_instance import MultiInstanceDataModule
from moomins.errors import ConfigError
from moomins.init.base import Initialisation
from moomins.models.compose import compose_instances
from moomins.models.illumination import Illumination
from moomins.models.poses import InstancePoses
from moomins.models.surfels import CanonicalSurfels
from moomins.models.system import LearningRates, MooMInsSystem, SystemConfig
from moomins.rasterizers import resolve_name
from moomins.registry import INITIALISERS, SURFEL_INITIALISERS
from moomins.scene import MultiInstanceScene

log = logging.getLogger("moomins")


def schedule_scale(model_cfg: DictConfig, max_steps: int) -> float:
    """Factor applied to every step count of the model config (2DGS's are for 30k steps)."""
    scale = model_cfg.get("schedule_scale", "auto")
    if scale in (None, "auto"):
        return max_steps / float(model_cfg.get("reference_steps", 30000))
    return float(scale)


def build_surfels(init: Initialisation, model_cfg: DictConfig, channels: int, seed: int) -> CanonicalSurfels:
    surfel_cfg = model_cfg.surfels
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


def typical_instance_size_px(scene: MultiInstanceScene) -> float:
    """Median sqrt(visible area) of the instances: how big an object looks in the image."""
    if scene.J == 0:
        return 0.0
    return float(np.median(np.sqrt(scene.visible_masks.reshape(scene.J, -1).sum(1))))


def shape_start_step(model_cfg: DictConfig, max_steps: int) -> int:
    """The step at which the surfels' shape is released (model.shape_start_fraction of the run)."""
    return int(round(float(model_cfg.get("shape_start_fraction", 0.0)) * max_steps))


def system_config(model_cfg: DictConfig, max_steps: int, seed: int, object_px: float = 0.0) -> SystemConfig:
    scale = schedule_scale(model_cfg, max_steps)
    blur_px = float(model_cfg.coarse_to_fine.sigma_rel) * object_px
    return SystemConfig(
        max_steps=max_steps,
        gaussian_dropout=float(model_cfg.gaussian_dropout),
        diffuse_warmup_steps=int(round(model_cfg.diffuse_warmup_steps * scale)),
        lambda_ssim=float(model_cfg.loss.lambda_ssim),
        loss_weights={k: float(v) for k, v in model_cfg.loss.weights.items()},
        loss_start={k: int(round(v * scale)) for k, v in model_cfg.loss.start.items()},
        normal_depth=str(model_cfg.normal_depth),
        shape_start_step=shape_start_step(model_cfg, max_steps),
        blur_start_px=float(blur_px),
        blur_until_step=int(round(float(model_cfg.coarse_to_fine.until_fraction) * max_steps)),
        coarse_translation_only=bool(model_cfg.coarse_to_fine.get("translation_only", False)),
        lr=LearningRates(**{k: float(v) for k, v in model_cfg.lr.items()}),
        seed=seed,
    )


def build_system(cfg: DictConfig, scene: MultiInstanceScene, init: Initialisation) -> MooMInsSystem:
    """Surfels, poses and illumination from the initialisation; probes in the box of G_multi."""
    seed = int(cfg.seed)
    surfels = build_surfels(init, cfg.model, scene.channels, seed)
    poses = InstancePoses(torch.as_tensor(init.R).float(), torch.as_tensor(init.t).float())
    paint = None
    if str(cfg.model.surfels.get("albedo_init", "constant")) == "project" or \
            str(cfg.model.surfels.get("geometry", "init")) == "hull":
        paint = _albedo_painter(scene)
        paint(surfels, poses)
    illumination = Illumination(**OmegaConf.to_container(cfg.model.illumination, resolve=True))
    with torch.no_grad():
        R, t = poses.matrices()
        placed = compose_instances(surfels.activated(), R, t, torch.arange(poses.J))
        generator = torch.Generator().manual_seed(seed + 5)
        illumination.reset_probe_positions(placed.means.min(0).values, placed.means.max(0).values, generator)
    system = MooMInsSystem(
        surfels=surfels,
        poses=poses,
        illumination=illumination,
        K=torch.as_tensor(scene.K).float(),
        width=scene.width,
        height=scene.height,
        rasterizer=resolve_name(str(cfg.rasterizer.name)),
        config=system_config(cfg.model, int(cfg.trainer.max_steps), seed, typical_instance_size_px(scene)),
    )
    hull = str(cfg.model.surfels.get("geometry", "init")) == "hull"
    if hull:
        system.coarse_end_hooks.append(_hull_builder(scene, cfg.model.surfels, seed))
    if paint is not None and (hull or system.config.coarse_translation_only):
        # new surfels, or poses that the coarse phase moved: paint again
        system.coarse_end_hooks.append(lambda s: paint(s.surfels, s.poses))
    return system


def _hull_builder(scene: MultiInstanceScene, surfel_cfg: DictConfig, seed: int):  # noqa: ANN202
    """callable(system): replace the canonical surfels by surfels on the visual hull."""
    from moomins.init.priors.visual_hull import carve_visual_hull, surfels_on_mesh
    from moomins.models.initialisers import frames_with_normal, point_cloud_surfels
    from moomins.models.optim_ops import replace_all

    masks = torch.from_numpy(scene.amodal_masks)
    K = torch.as_tensor(scene.K).float()

    def build(system: MooMInsSystem) -> None:
        with torch.no_grad():
            R, t = system.poses.matrices()
            active = system.poses.active.cpu()
            means = system.surfels.params["means"].detach().cpu()
            center = means.mean(0)
            half = 1.3 * float((means - center).norm(dim=-1).max())
            hull = carve_visual_hull(R[active].cpu(), t[active].cpu(), K, masks[active], center, half,
                                     resolution=int(surfel_cfg.get("hull_resolution", 64)),
                                     min_fraction=float(surfel_cfg.get("hull_min_fraction", 0.85)))
            points, normals = surfels_on_mesh(hull.mesh, int(surfel_cfg.count), seed)
            fresh = point_cloud_surfels(points, None, channels=system.surfels.channels,
                                        opacity=float(surfel_cfg.get("hull_opacity", 0.5)),
                                        roughness=float(surfel_cfg.roughness), seed=seed)
            tensors = {k: v.detach().clone() for k, v in fresh.params.items()}
            tensors["quats"] = frames_with_normal(torch.as_tensor(normals, dtype=torch.float32))
            replace_all(system.surfels, system.optimizer_torch(), tensors)
            system.extent = system.surfels.radius()
        log.info("geometry carved from %d silhouettes: %d surfels on a hull of %d vertices (voxel %.3g)",
                 hull.views, system.surfels.n, len(hull.mesh.vertices), hull.voxel_size)

    return build


def _albedo_painter(scene: MultiInstanceScene):  # noqa: ANN202
    """callable(surfels, poses): paint the albedo from the photo through the current poses."""
    from moomins.models.initialisers import project_albedo

    image, masks = torch.from_numpy(scene.image).float(), torch.from_numpy(scene.visible_masks)
    K = torch.as_tensor(scene.K).float()

    def paint(surfels: CanonicalSurfels, poses: InstancePoses) -> None:
        with torch.no_grad():
            R, t = poses.matrices()
            active = poses.active
            count = project_albedo(surfels, R[active].cpu(), t[active].cpu(), K, image, masks[active.cpu()])
        log.info("albedo painted from the photo through the current poses: %d of %d surfels", count, surfels.n)

    return paint


def train_scene(cfg: DictConfig, scene: MultiInstanceScene, out_dir: Path,
                reference: Optional[MultiInstanceScene] = None,
                timings: Optional[dict[str, float]] = None) -> dict[str, Any]:
    """Initialise, optimise for ``trainer.max_steps`` steps and write the run outputs to out_dir.

    ``reference``: the scene with ground truth when ``scene``'s masks came from a segmenter;
    the evaluation matches the instances to its GT ones by mask IoU. ``timings``: seconds of
    the stages before this one (loading, segmentation), recorded in metrics.json with the rest.
    """
    timings = dict(timings or {})
    from moomins.callbacks import build_callbacks

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    marker = out_dir / "RUNNING"
    marker.write_text("this run has not finished; its outputs are incomplete\n")
    started = time.time()
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)

    stage = time.time()
    init = INITIALISERS.get(str(cfg.init.name))(scene, cfg.init, int(cfg.seed))
    timings["initialisation"] = time.time() - stage
    log.info("init=%s: %.1f s", cfg.init.name, timings["initialisation"])
    system = build_system(cfg, scene, init)
    log.info("rasterizer: %s", system.rasterizer_name)
    datamodule = MultiInstanceDataModule(
        scene, steps=int(cfg.trainer.max_steps), instance_dropout=float(cfg.model.instance_dropout),
        background=str(cfg.model.background), seed=int(cfg.seed), active=lambda: system.poses.active,
        mask_band_px=int(cfg.model.get("mask_band_px", 0)),
    )
    callbacks = build_callbacks(cfg, scene, init, out_dir, reference=reference)
    trainer = L.Trainer(
        max_steps=int(cfg.trainer.max_steps),
        accelerator=str(cfg.trainer.get("accelerator", "auto")),
        devices=cfg.trainer.get("devices", 1),
        log_every_n_steps=int(cfg.trainer.get("log_every_n_steps", 10)),
        enable_progress_bar=bool(cfg.trainer.get("enable_progress_bar", True)),
        enable_model_summary=False,
        logger=TensorBoardLogger(str(out_dir), name="tensorboard", version=""),
        default_root_dir=str(out_dir),
        callbacks=callbacks,
        num_sanity_val_steps=0,
        limit_val_batches=0,
    )
    stage = time.time()
    ckpt_path = cfg.get("ckpt_path")
    if ckpt_path is not None and not Path(str(ckpt_path)).is_file():
        raise ConfigError(f"ckpt_path={ckpt_path}: no such checkpoint file")
    trainer.fit(system, datamodule=datamodule, ckpt_path=None if ckpt_path is None else str(ckpt_path))
    # fit includes the evaluation callback's init and final meshes; they are reported apart
    timings["optimisation"] = time.time() - stage
    mesh_seconds = _mesh_seconds(callbacks)
    timings.update(mesh_seconds)
    timings["optimisation"] -= sum(mesh_seconds.values())
    summary = finish_run(system, scene, init, callbacks, out_dir, seconds=time.time() - started, cfg=cfg,
                         timings=timings)
    marker.unlink(missing_ok=True)
    return summary


def _callback(callbacks: list[L.Callback], kind: type) -> Any:
    return next((c for c in callbacks if isinstance(c, kind)), None)


def _mesh_seconds(callbacks: list[L.Callback]) -> dict[str, float]:
    """Seconds the mesh evaluator spent per stage ({"mesh_init": s, "mesh_final": s})."""
    from moomins.callbacks.evaluation import EvaluationCallback

    evaluation = _callback(callbacks, EvaluationCallback)
    out: dict[str, float] = {}
    for stage, result in ((evaluation.results if evaluation is not None else {}) or {}).items():
        if isinstance(result, dict) and result.get("mesh_seconds") is not None:
            out[f"mesh_{stage}"] = float(result["mesh_seconds"])
    return out


def finish_run(system: MooMInsSystem, scene: MultiInstanceScene, init: Initialisation,
               callbacks: list[L.Callback], out_dir: Path, seconds: float, cfg: DictConfig,
               timings: Optional[dict[str, float]] = None) -> dict[str, Any]:
    """Write poses.json, canonical.ply, renders/ and, last, metrics.json."""
    from moomins.callbacks.evaluation import EvaluationCallback
    from moomins.outputs import instance_records, metrics_block, write_canonical_ply, write_metrics, \
        write_poses, write_renders

    with torch.no_grad():
        R, t = system.poses.matrices()
        R, t = R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy()
        active = system.poses.active.detach().cpu().numpy()
        rendered = system.render(system.poses.active.nonzero().squeeze(1), dropout=False)
    write_poses(out_dir / "poses.json", R, t, scene.instance_ids, ~active)
    write_canonical_ply(out_dir / "canonical.ply", dict(system.surfels.params))
    write_renders(out_dir / "renders", rendered["c_pre"].detach().cpu().numpy(),
                  rendered["raster"].alpha.detach().cpu().numpy(), scene)
    evaluation = _callback(callbacks, EvaluationCallback)
    results = evaluation.results if evaluation is not None else {"init": None, "final": None}
    gt_index = evaluation.evaluator.gt_index if evaluation is not None else None
    removal = getattr(system, "removal_errors", None)
    payload = {
        "units": "mm" if init.units == "mm" else "sfm",
        # MTE and d_c are measured after the Sim(3) alignment onto the ground truth: in its units
        "error_units": scene.units,
        "init": metrics_block(results["init"]),
        "final": metrics_block(results["final"]),
        "instances": instance_records(scene.instance_ids, gt_index, ~active, results["final"], removal),
        "steps": int(system.global_step),
        "seconds": float(seconds),
        "timings": {k: round(float(v), 2) for k, v in (timings or {}).items()},
        "rasterizer": system.rasterizer_name,
        "surfels": int(system.surfels.n),
        "instances_active": int(active.sum()),
        "initialisation": init.report,
        "status": "finished",
    }
    write_metrics(out_dir / "metrics.json", payload)
    return payload
