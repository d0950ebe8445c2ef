"""Every config file in conf/ composes (real Hydra), every experiment, ablation and sweep
instantiates, and the command line validates the config."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from moomins.train import CONFIG_DIR
from tests.conftest import compose_config

CONF = Path(CONFIG_DIR)
# Groups chosen with `+group=name` (not in train.yaml's defaults list).
ADDED_GROUPS = {"experiment", "ablation", "sweep"}


def _all_options() -> list[tuple[str, str]]:
    return sorted((p.parent.name, p.stem) for p in CONF.glob("*/*.yaml"))


@functools.lru_cache(maxsize=None)
def _composed(group: str, name: str):  # noqa: ANN202
    """conf/train.yaml with ``[+]group=name``, composed once for the tests of this file (read-only)."""
    prefix = "+" if group in ADDED_GROUPS else ""
    return compose_config([f"{prefix}{group}={name}"])


def test_conf_has_every_group_of_the_design() -> None:
    groups = {p.name for p in CONF.iterdir() if p.is_dir()}
    assert groups >= {"data", "model", "rasterizer", "init", "callbacks", "trainer", "experiment", "ablation", "sweep"}


@pytest.mark.parametrize(("group", "name"), _all_options())
def test_every_config_file_composes(group: str, name: str) -> None:
    cfg = _composed(group, name)
    container = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    assert isinstance(container, dict) and {"data", "model", "rasterizer", "trainer"} <= set(container)
    missing = OmegaConf.missing_keys(cfg)
    # The only values a user must always give are where their data lives.
    assert missing <= {"data.scene_dir", "data.dir", "segmenter.path", "segmenter.prompt", "segmenter.checkpoint"}, missing


# The command-line cases run in ONE helper process (tests/datamodules/readers/cli_driver.py runs
# ``python -m moomins.train`` per job with runpy: interpreter start-up is most of the cost).
CLI_CASES = {
    "unknown_option": ["rasterizer=nope", "trainer.max_steps=0"],
    "bad_value": ["trainer.max_steps=-3"],
    "wrong_type": ["model.lr.means=abc", "trainer.max_steps=0"],
    "unknown_key": ["+model.lr.means_typo=1", "trainer.max_steps=0"],
}


@pytest.fixture(scope="module")
def cli(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, str]]:
    """(exit code, stderr) of ``python -m moomins.train`` for each of CLI_CASES."""
    repo = CONF.parent
    work = tmp_path_factory.mktemp("cli")
    jobs = [{"name": name, "argv": [*argv, f"hydra.run.dir={work / name}"]} for name, argv in CLI_CASES.items()]
    (work / "jobs.json").write_text(json.dumps(jobs))
    env = {**os.environ, "PYTHONPATH": str(repo), "HYDRA_FULL_ERROR": "0"}
    subprocess.run([sys.executable, str(repo / "tests" / "datamodules" / "readers" / "cli_driver.py"),
                    str(work / "jobs.json"), str(work / "results.json")], cwd=repo, env=env, check=True, timeout=300)
    results = json.loads((work / "results.json").read_text())
    return {name: (r["code"], r["stderr"]) for name, r in results.items()}


def test_unknown_option_fails_at_composition(cli: dict) -> None:
    code, stderr = cli["unknown_option"]
    assert code != 0 and "nope" in stderr


def test_bad_value_fails_with_one_clear_line(cli: dict) -> None:
    code, stderr = cli["bad_value"]
    assert code == 2
    assert "trainer.max_steps must be an integer >= 0" in stderr and "Traceback" not in stderr


@pytest.mark.parametrize(("case", "key"), [("wrong_type", "model.lr.means"), ("unknown_key", "means_typo")])
def test_a_wrong_type_or_key_fails_naming_it_without_a_traceback(cli: dict, case: str, key: str) -> None:
    """``model.lr.means=abc`` fails as Hydra composes (its message names the key); a key Hydra
    force-adds (``+model.lr.means_typo=1``) fails the schema check before anything runs."""
    code, stderr = cli[case]
    assert code != 0 and key in stderr, stderr
    assert "Traceback" not in stderr


# ---------------------------------------------------------------- structured configs, instantiated
EXPERIMENT_LIKE = sorted((p.parent.name, p.stem) for group in ADDED_GROUPS for p in CONF.glob(f"{group}/*.yaml"))


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """A 200x150 BOP scene with four boxes and its ground truth (tests/data/fixtures.py)."""
    from moomins.datamodules.readers import load_scene
    from tests.data.fixtures import write_bop_scene

    scene_dir = write_bop_scene(tmp_path_factory.mktemp("tiny_bop")).scene_dir
    return load_scene({"reader": "bop", "scene_dir": str(scene_dir), "image_id": 0, "obj_id": 1})


def _initialisation(cfg, scene):  # noqa: ANN001, ANN202
    """The experiment's own initialiser where it is the cheap gt_noise, else the GT poses on a sphere
    (an SfM initialisation is tested in tests/init; here the model is what is instantiated)."""
    from moomins.init.base import Initialisation
    from moomins.registry import INITIALISERS

    if cfg.init.name == "gt_noise":
        return INITIALISERS.get("gt_noise")(scene, cfg.init, int(cfg.seed))
    return Initialisation(R=scene.gt_R, t=scene.gt_t, geometry="sphere", units="mm",
                          radius=0.5 * float(scene.diameter), center=np.zeros(3))


@pytest.mark.parametrize(("group", "name"), EXPERIMENT_LIKE)
def test_every_experiment_ablation_and_sweep_instantiates(group: str, name: str, tiny_scene, tmp_path: Path) -> None:
    """The system, the datamodule and the callbacks of each config (on a tiny scene in place of its
    data); its data, init and segmenter configs are instantiated as their schemas."""
    from moomins.build import build_callbacks, build_datamodule, build_system
    from moomins.callbacks import EvaluationCallback
    from moomins.configs.data import DATA_SCHEMAS
    from moomins.configs.initialisation import INIT_SCHEMAS, SEGMENTER_SCHEMAS
    from moomins.configs.store import check_config, to_schema
    from moomins.models.system import MooMInsSystem

    cfg = _composed(group, name)
    check_config(cfg)
    assert to_schema(cfg.data, DATA_SCHEMAS[cfg.data.reader], "data").reader == cfg.data.reader
    assert to_schema(cfg.init, INIT_SCHEMAS[cfg.init.name], "init").name == cfg.init.name
    assert to_schema(cfg.segmenter, SEGMENTER_SCHEMAS[cfg.segmenter.name], "segmenter").name == cfg.segmenter.name
    system = build_system(cfg, tiny_scene, _initialisation(cfg, tiny_scene))
    assert isinstance(system, MooMInsSystem) and system.schedule.max_steps == cfg.trainer.max_steps
    assert system.config.gaussian_dropout == cfg.model.gaussian_dropout
    item = build_datamodule(cfg, tiny_scene, system).dataset[0]
    assert item.target.shape == tiny_scene.image.shape and bool(item.kept.any())
    callbacks = build_callbacks(cfg, tiny_scene, tmp_path)
    assert isinstance(callbacks[0], EvaluationCallback)


def test_ablations_change_what_they_name() -> None:
    from moomins.build import callbacks_config, model_config

    assert model_config(_composed("ablation", "no_mask_loss")).loss.weights.mask == 0.0
    assert model_config(_composed("ablation", "no_gaussian_dropout")).gaussian_dropout == 0.0
    assert model_config(_composed("ablation", "no_far")).illumination.use_far is False
    assert callbacks_config(_composed("ablation", "no_removal")).instance_removal.enabled is False
    demo = model_config(_composed("experiment", "demo"))  # the default model, unscaled
    assert demo.schedule_scale == 1.0 and demo.surfels.albedo_init == "project"
    assert model_config(_composed("experiment", "xyz_synth")).coarse_to_fine.translation_only is True  # staged




def test_model_hull_is_the_joint_schedule_on_a_carved_hull() -> None:
    hull = compose_config(["model=hull"]).model
    joint = compose_config(["model=moomins"]).model
    assert hull.surfels.geometry == "hull" and hull.coarse_to_fine.translation_only is True
    assert hull.shape_start_fraction == joint.shape_start_fraction == 0.0
    assert hull.surfels.albedo_init == joint.surfels.albedo_init and hull.lr == joint.lr


def test_model_paper_is_exactly_the_papers_schedule() -> None:
    """model=paper pins the paper's values (it is not an alias of the default model)."""
    paper = compose_config(["model=paper"]).model
    assert (paper.mask_band_px, paper.coarse_to_fine.sigma_rel, paper.shape_start_fraction) == (0, 0.0, 0.0)
    assert not paper.coarse_to_fine.translation_only and paper.surfels.albedo_init == "constant"
    assert (paper.lr.pose_rotation, paper.lr.pose_rotation_final) == (1e-3, 1e-5)
    assert (paper.lr.pose_translation, paper.lr.pose_translation_final) == (1e-3, 1e-5)
    assert (paper.instance_dropout, paper.gaussian_dropout, paper.loss.lambda_ssim) == (0.6, 0.3, 0.2)
    assert dict(paper.loss.weights) == {"photometric": 1.0, "mask": 1.0, "normal": 0.05, "distortion": 1000.0}
    assert dict(paper.loss.start) == {"photometric": 0, "mask": 0, "normal": 7000, "distortion": 3000}
    default = compose_config([]).model
    assert OmegaConf.to_container(default) != OmegaConf.to_container(paper)


def test_model_unscaled_is_the_paper_run_as_the_first_steps_of_its_schedule_with_a_slower_turn() -> None:
    from moomins.build import build_schedule, callbacks_config, model_config

    cfg = compose_config(["model=unscaled", "trainer.max_steps=1200"])
    paper = compose_config(["model=paper"]).model
    unscaled = cfg.model
    assert unscaled.schedule_scale == 1.0 and unscaled.surfels.albedo_init == "project"
    differs = {key for key in paper if paper[key] != unscaled[key]}
    assert differs == {"schedule_scale", "surfels", "lr"}
    assert {k for k in paper.lr if paper.lr[k] != unscaled.lr[k]} == {"pose_rotation"}
    assert unscaled.lr.pose_rotation == 3e-4 and unscaled.lr.pose_rotation_final == paper.lr.pose_rotation_final
    assert {k for k in paper.surfels if paper.surfels[k] != unscaled.surfels[k]} == {"albedo_init"}
    class _Scene:  # the schedule only needs the instance size
        J, visible_masks = 0, None
    schedule = build_schedule(model_config(cfg), callbacks_config(cfg), 1200, _Scene())  # type: ignore[arg-type]
    assert schedule.lr_decay_steps == 30000 and schedule.diffuse_until_step == 700
    assert schedule.loss_starts["distortion"] == 3000 and schedule.density.densify_from == 500
