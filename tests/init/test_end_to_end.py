"""A bare photo folder (image + camera, no masks) runs end to end: segmenter=classical, init=sfm,
a few training steps."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from moomins.datamodules.readers import load_scene
from moomins.init.segmentation import segment
from tests.conftest import compose_config


def _bare_folder(scene_dir: Path, die_scene, out: Path) -> Path:
    out.mkdir()
    shutil.copy(scene_dir / "rgb" / "000000.png", out / "image.png")
    (out / "camera.json").write_text(json.dumps({"K": die_scene.K.tolist(), "units": "mm"}))
    return out


def test_a_bare_image_folder_runs_end_to_end_with_the_classical_segmenter(die_scene_dir, die_scene,
                                                                          tmp_path: Path) -> None:
    from moomins.pipeline import train_scene

    folder = _bare_folder(die_scene_dir, die_scene, tmp_path / "photo")
    cfg = compose_config([
        "data=folder", f"data.dir={folder}", "segmenter=classical", "init=sfm", "rasterizer=torch",
        "trainer.max_steps=2", "trainer.enable_progress_bar=false", "model.surfels.count=200",
        "callbacks.mesh_eval.enabled=false", "callbacks.image_logging.enabled=false",
        "callbacks.adc.mode=off", "callbacks.instance_removal.enabled=false",
        # The cheap variant (no simulated views, one mapping run): this test is about the wiring.
        "init.features.tilt=1.0", "init.mapper_runs=1",
    ])
    scene = load_scene(cfg.data)
    assert not scene.has_masks and scene.J == 0
    scene, report = segment(scene, cfg.segmenter)
    assert report["name"] == "classical" and abs(scene.J - die_scene.J) <= 1

    summary = train_scene(cfg, scene, tmp_path / "run")
    run = tmp_path / "run"
    poses = json.loads((run / "poses.json").read_text())
    metrics = json.loads((run / "metrics.json").read_text())
    entries = poses if isinstance(poses, list) else poses.get("instances", poses)
    assert len(entries) == scene.J
    assert metrics["units"] == "sfm" and metrics["steps"] >= 2
    assert np.isfinite([v for e in entries for v in e["cam_t_m2c"]]).all()
    assert summary is not None


def test_the_command_line_segments_a_bop_scene_and_evaluates_against_its_ground_truth(die_scene_dir,
                                                                                      tmp_path: Path) -> None:
    """python -m moomins.train with segmenter=classical on a scene that HAS GT masks: the method
    gets the new masks only, the evaluation matches them to the GT instances by IoU."""
    import subprocess
    import sys

    run = tmp_path / "run"
    result = subprocess.run([
        sys.executable, "-m", "moomins.train", "data=bop", f"data.scene_dir={die_scene_dir}",
        "segmenter=classical", "init=sfm", "trainer.max_steps=2", "trainer.enable_progress_bar=false",
        "model.surfels.count=200", "callbacks.mesh_eval.enabled=false", "callbacks.image_logging.enabled=false",
        "callbacks.adc.mode=off", "callbacks.instance_removal.enabled=false",
        "init.features.tilt=1.0", "init.mapper_runs=1", f"hydra.run.dir={run}",
    ], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "segmenter=classical" in result.stderr + result.stdout
    metrics = json.loads((run / "metrics.json").read_text())
    matched = [i for i in metrics["instances"] if i["gt_index"] is not None]
    assert len(matched) >= 0.9 * len(metrics["instances"]) and np.isfinite(metrics["final"]["mre_deg"])
    assert {"loading", "segmentation", "initialisation", "optimisation"} <= set(metrics["timings"])
    assert "outputs:" in result.stdout and "stages :" in result.stdout
