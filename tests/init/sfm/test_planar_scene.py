"""``init=sfm`` takes the planar path on a small generated scene of packs lying flat."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from moomins.registry import INITIALISERS
from tests.init.conftest import init_config

# Cheap settings: one mapping run, no affine-simulated views (the packs' faces are frontal).
FAST = ("init.mapper_runs=1", "init.features.tilt_angles=0")


@pytest.fixture(scope="module")
def box_scene(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """8 packs, all front up, 320x240, a wide lens so that perspective shows."""
    from moomins.datamodules.readers import load_scene
    from moomins.synth import generate_scene

    out: Path = tmp_path_factory.mktemp("planar_box") / "scene"
    generate_scene("box", instances=8, width=320, height=240, seed=5, out=out, distance=300.0, focal=500.0,
                   spp=8, flip=0.0, side=0.0, variant="scalar_rgb")
    return load_scene({"reader": "bop", "scene_dir": str(out), "image_id": 0, "obj_id": 1})


def test_the_planar_path_poses_packs_lying_flat(box_scene: Any) -> None:
    init = INITIALISERS.get("sfm")(box_scene, init_config("sfm", *FAST), 0)
    report = init.report
    planar = report["planar"]
    assert planar["groups"] and planar["groups"][0] >= 5
    how = [s["how"] for s in report["status"]]
    assert how.count("planar") == planar["groups"][0] == report["registered"]
    assert report["flips"]["final"] == "skipped: planar reference"
    errors = np.asarray(report["gt"]["rot_deg"])  # Sim(3) over all 8, the guesses included
    assert np.mean(errors < 15.0) >= 0.85 and np.median(errors) < 8.0, errors
    assert init.geometry == "points" and np.abs(init.points).max() < 5.0  # a flat cloud, SfM units


def test_without_the_planar_path_colmap_alone_gets_the_packs_wrong(box_scene: Any) -> None:
    init = INITIALISERS.get("sfm")(box_scene, init_config("sfm", *FAST, "init.planar.enabled=false"), 0)
    assert "planar" not in init.report
    assert np.median(init.report["gt"]["rot_deg"]) > 30.0
