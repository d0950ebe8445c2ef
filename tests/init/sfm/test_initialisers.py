"""init=sfm against init=sfm_plain on a generated die scene (40 dice, 640x480)."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.errors import ConfigError
from moomins.init.base import Initialisation
from moomins.registry import INITIALISERS
from tests.init.conftest import init_config


def _within(init: Initialisation, degrees: float) -> float:
    return float(np.mean(np.asarray(init.report["gt"]["rot_deg"]) < degrees))


def test_sfm_gets_70_percent_of_the_dice_within_the_convergence_radius(sfm_die) -> None:
    init = sfm_die
    assert _within(init, 15.0) >= 0.7, init.report["gt"]
    assert init.report["gt"]["all"]["within_15"] == pytest.approx(_within(init, 15.0))


def test_sfm_clearly_beats_the_plain_colmap_pipeline(sfm_die, sfm_plain_die) -> None:
    assert _within(sfm_die, 15.0) >= _within(sfm_plain_die, 15.0) + 0.3
    assert sfm_die.report["registered"] > sfm_plain_die.report["registered"]


@pytest.mark.parametrize("fixture", ["sfm_die", "sfm_plain_die"])
def test_the_initialisation_covers_every_instance_and_reports_what_it_did(fixture, request, die_scene) -> None:
    init = request.getfixturevalue(fixture)
    J = die_scene.J
    assert init.R.shape == (J, 3, 3) and init.t.shape == (J, 3)
    assert np.allclose(init.R @ np.swapaxes(init.R, 1, 2), np.eye(3), atol=1e-6)
    assert np.all(np.linalg.det(init.R) > 0) and np.all(init.t[:, 2] > 0)
    assert init.units == "sfm"
    report = init.report
    assert len(report["status"]) == J and report["registered"] + len(report["flagged"]) == J
    assert {"timings_s", "models", "stages", "gt"} <= set(report)
    if init.geometry == "points":
        assert init.points.shape[1] == 3 and init.colours.shape == (len(init.points), 3)
        assert np.abs(np.median(init.points, axis=0)).max() < np.percentile(np.abs(init.points), 90)
    else:
        assert init.radius > 0


def test_sfm_report_counts_stages_models_and_flips(sfm_die) -> None:
    report = sfm_die.report
    assert report["stages"]["colmap"] <= report["stages"]["final"] <= sfm_die.R.shape[0]
    assert report["models"] and all(m["instances"] >= 3 for m in report["models"])
    assert {"models", "models_mirrored", "final"} <= set(report["flips"])
    assert report["front_fraction"] > 0.9  # the kept model sees the near side of the object
    runs = report["mapper_runs"]
    assert 1 <= len(runs) <= 6 and max(runs[-1]["front"], 1 - runs[-1]["front"]) >= 0.95
    assert sfm_die.geometry == "points" and len(sfm_die.points) > 200


def test_a_metric_prior_makes_the_run_metric(die_scene) -> None:
    # Cheap settings: the scale, not the accuracy, is under test here.
    cfg = init_config("sfm", "init.metric_scale.plane_distance=600.0", "init.mapper_runs=1")
    init = INITIALISERS.get("sfm")(die_scene, cfg, 0)
    assert init.units == "mm" and init.report["scale"]["prior"] == "plane_distance"
    registered = [s["how"] for s in init.report["status"]]
    index = [j for j, how in enumerate(registered) if not how.startswith("guess")]
    # The support plane is 600 mm away, so the instances' centres are ~20 mm nearer.
    assert 540 < np.median(init.t[index, 2]) < 600


def test_bad_options_and_scenes_raise_config_errors(die_scene) -> None:
    with pytest.raises(ConfigError, match="init.matching.ratoi"):
        INITIALISERS.get("sfm")(die_scene, init_config("sfm", "+init.matching.ratoi=0.8"), 0)
    with pytest.raises(ConfigError, match="init.matching.ratoi"):  # a plain dict: the same conversion
        INITIALISERS.get("sfm")(die_scene, {"matching": {"ratoi": 0.8}}, 0)
    with pytest.raises(ConfigError, match="init.mapper_runs must be int, got 'many'"):
        INITIALISERS.get("sfm")(die_scene, {"mapper_runs": "many"}, 0)
    with pytest.raises(ConfigError, match=r"unknown keys \['init.mapper_runs'\].*'min_model_size'"):
        INITIALISERS.get("sfm_plain")(die_scene, {"mapper_runs": 1}, 0)
    with pytest.raises(ConfigError, match="at least 3 instances"):
        INITIALISERS.get("sfm")(die_scene.select([0, 1]), init_config("sfm"), 0)
