"""``python -m moomins.train`` end to end: a multirun runs every job (a failed one included), and a
scene without ground truth is a normal run (poses and meshes, no error metrics)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# A few real steps, nothing optional: these tests are about the command line.
TINY = ["trainer.max_steps=3", "trainer.enable_progress_bar=false", "model.surfels.count=100", "rasterizer=torch",
        "callbacks.image_logging.enabled=false", "callbacks.instance_removal.enabled=false", "callbacks.adc.mode=off"]


def _train(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([sys.executable, "-m", "moomins.train", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)


def test_a_multirun_runs_both_jobs(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    result = _train("-m", "data=bop", f"data.scene_dir={tiny_die_scene_dir}", "seed=0,1", *TINY,
                    "callbacks.mesh_eval.enabled=false", f"hydra.sweep.dir={tmp_path}")
    assert result.returncode == 0, result.stderr[-2000:]
    for job in ("0", "1"):
        metrics = json.loads((tmp_path / job / "metrics.json").read_text())
        assert metrics["status"] == "finished" and metrics["steps"] == 3


def test_a_failing_job_does_not_stop_the_multirun(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    # job #0 asks for an object the scene does not have; job #1 is fine
    result = _train("-m", "data=bop", f"data.scene_dir={tiny_die_scene_dir}", "data.obj_id=9,1", *TINY,
                    "callbacks.mesh_eval.enabled=false", f"hydra.sweep.dir={tmp_path}")
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    listing = next(line for line in result.stderr.splitlines() if line.startswith("error: 1 of 2 jobs failed: "))
    assert "#0 (" in listing and "data.obj_id=9" in listing and "#1" not in listing
    assert json.loads((tmp_path / "1" / "metrics.json").read_text())["status"] == "finished"
    assert not (tmp_path / "0" / "metrics.json").exists()


def test_a_scene_without_ground_truth_gives_poses_and_meshes(tmp_path: Path) -> None:
    from tests.data.fixtures import write_photo_folder

    folder = write_photo_folder(tmp_path / "photo", width=120, height=90, instances=4)["dir"]
    run = tmp_path / "run"
    result = _train("data=folder", f"data.dir={folder}", "init=sfm", *TINY, "callbacks.mesh_eval.mesh.n_views=8",
                    "callbacks.mesh_eval.mesh.resolution=32", "callbacks.mesh_eval.mesh.voxels_per_radius=20",
                    f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert (run / "mesh_init.ply").is_file() and (run / "mesh.ply").is_file() and not (run / "RUNNING").exists()
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "finished" and metrics["ground_truth"] is False
    for stage in ("init", "final"):
        assert metrics[stage] == {key: None for key in ("mre_deg", "mte", "mre_sym_deg", "mte_sym", "mte_obj", "chamfer",
                                                        "chamfer_est_to_gt", "chamfer_gt_to_est")}
    assert all(r["gt_index"] is None and r["re_deg"] is None for r in metrics["instances"])
    assert "no ground truth: poses and mesh only" in result.stdout
