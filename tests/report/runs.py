"""Real runs of ``python -m moomins.train`` for the report and export tests: a few steps on the
tiny die scene, nothing optional (the tests are about the files a run leaves)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TINY = ["trainer.max_steps=3", "trainer.enable_progress_bar=false", "trainer.log_every_n_steps=1",
        "model.surfels.count=100", "rasterizer=torch", "callbacks.image_logging.enabled=false",
        "callbacks.instance_removal.enabled=false", "callbacks.adc.mode=off", "callbacks.mesh_eval.enabled=false",
        "callbacks.depth_search.enabled=false"]


def run_cli(module: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m MODULE ARGS`` from the repository root, as a user runs it."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)


def train(scene_dir: Path, *overrides: str, multirun: bool = False) -> subprocess.CompletedProcess:
    """A tiny real run of the bop scene ``scene_dir`` (name hydra.run.dir, or hydra.sweep.dir for a multirun)."""
    return run_cli("moomins.train", *(["-m"] if multirun else []), "data=bop", f"data.scene_dir={scene_dir}",
                   *TINY, *overrides)


def jobs(sweep_dir: Path, sweep: str) -> list[Path]:
    """The job folders of one sweep point, by seed."""
    found = [job for job in sorted(sweep_dir.iterdir())
             if job.is_dir() and f"+sweep={sweep}" in (job / ".hydra" / "overrides.yaml").read_text()]
    return sorted(found, key=lambda job: "seed=1" in (job / ".hydra" / "overrides.yaml").read_text())
