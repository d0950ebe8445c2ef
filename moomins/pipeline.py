"""Run what :mod:`moomins.build` builds: initialise, fit, write the outputs of a run.

``train_scene`` is what ``python -m moomins.train`` runs after loading the scene; tests call it
directly. The run folder's ``status.json`` (:mod:`moomins.run_folder`) says ``running`` from the
start, with the step of the last checkpoint, and at the end ``finished``, ``failed`` or
``interrupted`` with the message (also appended to ``train.log``). ``metrics.json`` is written
last, with ``"status": "finished"``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Optional

import lightning as L
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig

from moomins import bop_export, time_budget
from moomins.build import build_callbacks, build_datamodule, build_system
from moomins.callbacks import EvaluationCallback
from moomins.callbacks.checkpoint import RunInterrupted
from moomins.callbacks.evaluation import StageResult
from moomins.errors import ConfigError, MoominsError
from moomins.init.base import Initialisation
from moomins.models.system import MooMInsSystem, TrainingDiverged
from moomins.outputs import instance_records, metrics_block, write_canonical_ply, write_metrics, write_poses, \
    write_renders
from moomins.registry import INITIALISERS
from moomins.run_folder import CHECKPOINT, append_to_log, check_free, clear_run, read_status, record_steps, \
    write_status
from moomins.scene import MultiInstanceScene

log = logging.getLogger("moomins")


def _trainer(cfg: DictConfig, out_dir: Path, callbacks: list[L.Callback]) -> L.Trainer:
    trainer_cfg = cfg.trainer
    return L.Trainer(
        max_steps=int(trainer_cfg.max_steps),
        accelerator=str(trainer_cfg.accelerator),
        devices=trainer_cfg.devices,
        log_every_n_steps=int(trainer_cfg.log_every_n_steps),
        enable_progress_bar=bool(trainer_cfg.enable_progress_bar),
        enable_model_summary=False,
        logger=TensorBoardLogger(str(out_dir), name="tensorboard", version=""),
        default_root_dir=str(out_dir),
        callbacks=callbacks,
        enable_checkpointing=False,  # the one checkpoint is RUN/checkpoints/last.ckpt (RunCheckpoint)
        num_sanity_val_steps=0,
        limit_val_batches=0,
    )


def start_run(cfg: DictConfig, out_dir: Path) -> Optional[str]:
    """Check the run folder, clear it (``overwrite=true``), mark the run ``running``; the checkpoint
    to start from (``resume``'s last.ckpt, ``ckpt_path``, or None)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    resume, ckpt_path = cfg.get("resume"), cfg.get("ckpt_path")
    check_free(out_dir, bool(cfg.get("overwrite")), resume)
    step = 0
    if resume:
        if ckpt_path is not None:
            raise ConfigError(f"resume={resume} continues from {Path(str(resume)) / CHECKPOINT}; drop "
                              f"ckpt_path={ckpt_path}")
        ckpt_path = str(Path(str(resume)) / CHECKPOINT)
    if ckpt_path is not None and not Path(str(ckpt_path)).is_file():
        raise ConfigError(f"ckpt_path={ckpt_path}: no such checkpoint file")
    if resume:
        record_steps(Path(str(resume)), int(cfg.trainer.max_steps))
        step = int((read_status(out_dir) or {}).get("step", 0))
    elif cfg.get("overwrite"):
        clear_run(out_dir)
    write_status(out_dir, "running", step)
    return None if ckpt_path is None else str(ckpt_path)


def end_run(out_dir: Path, error: BaseException, step: int) -> None:
    """Record in status.json and train.log how the run ended with ``error``."""
    if isinstance(error, TrainingDiverged):
        checkpoint = out_dir / CHECKPOINT
        last = f"the last good checkpoint is {checkpoint}" if checkpoint.is_file() else "no checkpoint was saved"
        error.args = (f"{error}; {last}",)  # the error: line says it too
    interrupted = isinstance(error, (RunInterrupted, KeyboardInterrupt, SystemExit))
    message = str(error) if isinstance(error, MoominsError) else f"{type(error).__name__}: {error}"
    write_status(out_dir, "interrupted" if interrupted else "failed", step, message)
    append_to_log(out_dir, f"run {'interrupted' if interrupted else 'failed'} at step {step}: {message}")


def train_scene(cfg: DictConfig, scene: MultiInstanceScene, out_dir: Path,
                reference: Optional[MultiInstanceScene] = None,
                timings: Optional[dict[str, float]] = None) -> dict[str, Any]:
    """Initialise, optimise for ``trainer.max_steps`` steps and write the run outputs to out_dir.

    ``reference``: the scene with ground truth when ``scene``'s masks came from a segmenter;
    the evaluation matches the instances to its GT ones by mask IoU. ``timings``: seconds of
    the stages before this one (loading, segmentation), recorded in metrics.json with the rest.
    """
    timings = dict(timings or {})
    out_dir = Path(out_dir)
    ckpt_path = start_run(cfg, out_dir)
    system: Optional[MooMInsSystem] = None
    try:
        started = time.time()
        L.seed_everything(int(cfg.seed), workers=True, verbose=False)
        stage = time.time()
        init = INITIALISERS.get(str(cfg.init.name))(scene, cfg.init, int(cfg.seed))
        timings["initialisation"] = time.time() - stage
        log.info("init=%s: %.1f s", cfg.init.name, timings["initialisation"])
        plan = time_budget.plan_run(cfg, scene, init, out_dir)
        if plan is not None:
            timings["time_budget_probe"] = plan.probe_s
        system = build_system(cfg, scene, init)
        log.info("rasterizer: %s", system.rasterizer_name)
        datamodule = build_datamodule(cfg, scene, system)
        callbacks = build_callbacks(cfg, scene, out_dir, reference=reference)
        trainer = _trainer(cfg, out_dir, callbacks)
        stage = time.time()
        trainer.fit(system, datamodule=datamodule, ckpt_path=ckpt_path)
        evaluation = next((c for c in callbacks if isinstance(c, EvaluationCallback)), None)
        results = evaluation.results if evaluation is not None else {"init": None, "final": None}
        # fit includes the evaluation callback's init and final meshes; they are reported apart
        timings["optimisation"] = time.time() - stage
        mesh_seconds = {f"mesh_{name}": result.mesh.seconds for name, result in results.items()
                        if result is not None and result.mesh is not None}
        timings.update(mesh_seconds)
        timings["optimisation"] -= sum(mesh_seconds.values())
        summary = finish_run(system, scene, init, evaluation, out_dir, seconds=time.time() - started,
                             timings=timings, plan=plan)
    except BaseException as error:
        end_run(out_dir, error, 0 if system is None else int(system.global_step))
        raise
    write_status(out_dir, "finished", int(summary["steps"]))
    return summary


def finish_run(system: MooMInsSystem, scene: MultiInstanceScene, init: Initialisation,
               evaluation: Optional[EvaluationCallback], out_dir: Path, seconds: float,
               timings: Optional[dict[str, float]] = None,
               plan: Optional[time_budget.TimeBudgetPlan] = None) -> dict[str, Any]:
    """Write poses.json, canonical.ply, renders/ and, last, metrics.json."""
    with torch.no_grad():
        R, t = system.poses.matrices()
        R, t = R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy()
        active = system.poses.active.detach().cpu().numpy()
        rendered = system.render(system.poses.active.nonzero().squeeze(1), dropout=False)
    write_poses(out_dir / "poses.json", R, t, scene, ~active, bop_export.instance_scores(system, scene), init.units)
    bop_export.write_bop_results(out_dir, seconds)
    write_canonical_ply(out_dir / "canonical.ply", dict(system.surfels.params))
    write_renders(out_dir / "renders", rendered.image().detach().cpu().numpy(),
                  rendered.raster.alpha.detach().cpu().numpy(), scene)
    results: dict[str, Optional[StageResult]] = evaluation.results if evaluation is not None else {}
    final = results.get("final")
    ground_truth = evaluation is not None and evaluation.evaluator.available
    payload = {
        "units": "mm" if init.units == "mm" else "sfm",
        # MTE and d_c are measured after the Sim(3) alignment onto the ground truth: in its units
        "error_units": scene.units,
        "ground_truth": ground_truth,
        "init": metrics_block(results.get("init")),
        "final": metrics_block(final),
        "instances": instance_records(scene.instance_ids, evaluation.evaluator.gt_index if evaluation else None,
                                      ~active, final.poses if final is not None else None,
                                      None if system.removal_state is None else system.removal_state.errors),
        "steps": int(system.global_step),
        "seconds": float(seconds),
        "timings": {k: round(float(v), 2) for k, v in (timings or {}).items()},
        # the plan of trainer.time_budget_s beside what the optimisation took (None: no budget)
        "time_budget": None if plan is None else {
            **plan.to_dict(), "optimisation_s": round(float((timings or {}).get("optimisation", 0.0)), 2)},
        "rasterizer": system.rasterizer_name,
        "surfels": int(system.surfels.n),
        "instances_active": int(active.sum()),
        "nonfinite_steps": int(system.nonfinite_steps),  # skipped for a non-finite loss or gradient
        "initialisation": init.report,
        "status": "finished",
    }
    write_metrics(out_dir / "metrics.json", payload)
    return payload


__all__ = ["train_scene", "finish_run", "start_run", "end_run"]
