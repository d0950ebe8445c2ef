"""The callbacks and strategies built from conf/callbacks/default.yaml, and one short real run through all of them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from moomins.build import build_callbacks, build_system
from moomins.callbacks.checkpoint import RunCheckpoint
from moomins.callbacks.evaluation import EvaluationCallback
from moomins.callbacks.image_logging import ImageLogging
from moomins.callbacks.progress import MooMInsProgressBar
from moomins.datamodules.readers import load_scene
from moomins.registry import INITIALISERS
from moomins.strategy.density import DensityStrategy
from moomins.strategy.removal import RemovalStrategy
from tests.conftest import compose_config


def _cfg(scene_dir: Path, *extra: str):  # noqa: ANN202
    return compose_config(["data=bop", f"data.scene_dir={scene_dir}", "rasterizer=auto", *extra])


def _system(cfg, scene):  # noqa: ANN001, ANN202
    return build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))


def test_default_config_builds_every_callback_in_order(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    cfg = _cfg(tiny_die_scene_dir, "trainer.max_steps=3000", "model.surfels.count=50")
    scene = load_scene(cfg.data)
    callbacks = build_callbacks(cfg, scene, tmp_path)
    assert [type(c) for c in callbacks] == [EvaluationCallback, ImageLogging, MooMInsProgressBar, RunCheckpoint]
    assert callbacks[3].every_n_steps == 100 and callbacks[3].path == tmp_path / "checkpoints" / "last.ckpt"
    assert callbacks[0].mesh_evaluator is not None
    assert callbacks[2].evaluation is callbacks[0]  # the bar shows the evaluation's MRE
    system = _system(cfg, scene)
    assert isinstance(system.density, DensityStrategy) and isinstance(system.removal, RemovalStrategy)
    s = system.schedule.density
    # the default model (unscaled) runs the reference schedule's own steps: ADC's 2DGS schedule
    # unscaled from step 0 (densify from 500 to 15000 every 100, opacity reset every 3000)
    assert (s.offset, s.densify_from, s.densify_until, s.densify_every, s.reset_every) == (0, 500, 15000, 100, 3000)
    assert system.density.config.mode == "multi_instance" and set(system.schedule.removal_steps) == {1500, 2100, 2700}

    standard_cfg = _cfg(tiny_die_scene_dir, "callbacks.adc.mode=standard", "trainer.enable_progress_bar=false",
                        "model.surfels.count=50")
    standard = build_callbacks(standard_cfg, scene, tmp_path)
    assert _system(standard_cfg, scene).density.config.mode == "standard"
    assert not any(isinstance(c, MooMInsProgressBar) for c in standard)
    off_cfg = _cfg(tiny_die_scene_dir, "callbacks.adc.mode=off", "callbacks.mesh_eval.enabled=false",
                   "callbacks.instance_removal.enabled=false", "callbacks.image_logging.enabled=false",
                   "model.surfels.count=50")
    off = build_callbacks(off_cfg, scene, tmp_path)
    assert [type(c) for c in off] == [EvaluationCallback, MooMInsProgressBar, RunCheckpoint]
    assert off[0].mesh_evaluator is None
    off_system = _system(off_cfg, scene)
    assert off_system.density is None and off_system.removal is None and off_system.schedule.density is None
    with pytest.raises(Exception, match="unknown keys"):
        build_callbacks(_cfg(tiny_die_scene_dir, "+callbacks.adc.tresh=1"), scene, tmp_path)


def _tags(run_dir: Path) -> tuple[set[str], set[str], dict[str, list[float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars: dict[str, list[float]] = {}
    images: set[str] = set()
    for f in run_dir.rglob("events.out.tfevents.*"):
        acc = EventAccumulator(str(f), size_guidance={"images": 0, "scalars": 0})
        acc.Reload()
        images |= set(acc.Tags()["images"])
        for tag in acc.Tags()["scalars"]:
            scalars.setdefault(tag, []).extend(e.value for e in acc.Scalars(tag))
    return set(scalars), images, scalars


def test_a_short_run_densifies_checks_instances_logs_images_and_writes_meshes(tiny_die_scene_dir: Path,
                                                                              tmp_path: Path) -> None:
    from moomins.pipeline import train_scene

    # Small everywhere: the system's steps dominate. Mesh accuracy is tested in tests/eval.
    # model=moomins: the joint schedule densifies from step 0 (the default holds the shape for 60 %)
    cfg = _cfg(tiny_die_scene_dir, "model=moomins", "trainer.max_steps=12", "trainer.enable_progress_bar=false",
               "model.surfels.count=200", "trainer.log_every_n_steps=2",
               # densify at step 10 (no opacity reset: the scaled interval is at least 200 steps)
               "callbacks.adc.schedule_scale=0.01",
               "callbacks.instance_removal.at_fractions=[]", "callbacks.instance_removal.steps=[8]",
               "callbacks.image_logging.every_n_steps=6", "callbacks.mesh_eval.icp=false",
               "callbacks.mesh_eval.mesh.n_views=8", "callbacks.mesh_eval.mesh.resolution=32",
               "callbacks.mesh_eval.mesh.voxels_per_radius=20")
    scene = load_scene(cfg.data)
    train_scene(cfg, scene, tmp_path)
    assert (tmp_path / "mesh_init.ply").is_file() and (tmp_path / "mesh.ply").is_file()
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for stage in ("init", "final"):
        if scene.mesh is not None:
            assert metrics[stage]["chamfer"] is not None and metrics[stage]["chamfer"] > 0, stage
            assert metrics[stage]["chamfer_est_to_gt"] is not None and metrics[stage]["chamfer_gt_to_est"] is not None
    assert all(r["removal_error"] is not None for r in metrics["instances"] if not r["removed"])
    scalars, images, values = _tags(tmp_path)
    assert {"adc/surfels", "adc/cloned", "adc/split", "adc/pruned", "removal/sigma_r"} <= scalars, scalars
    assert len(values["adc/surfels"]) == 1
    assert {f"images/{name}" for name in ("target", "render", "error", "instance_error", "alpha", "normals")} <= images


def test_progress_bar_shows_step_loss_surfels_and_mre_once_known() -> None:
    from types import SimpleNamespace

    evaluation = SimpleNamespace(latest_mre=None)
    bar = MooMInsProgressBar(evaluation)
    trainer = SimpleNamespace(loggers=[], global_step=120,
                              progress_bar_metrics={"loss/total": 0.25, "surfels": 2048.0})
    module = SimpleNamespace()
    assert bar.get_metrics(trainer, module) == {"step": 120, "loss": 0.25, "surfels": 2048}
    evaluation.latest_mre = 3.14159
    assert bar.get_metrics(trainer, module)["mre"] == "3.142"
