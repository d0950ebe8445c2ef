"""Every config file in conf/ composes (real Hydra), and the command line validates it."""

from __future__ import annotations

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


def test_conf_has_every_group_of_the_design() -> None:
    groups = {p.name for p in CONF.iterdir() if p.is_dir()}
    assert groups >= {"data", "model", "rasterizer", "init", "callbacks", "trainer", "experiment", "ablation", "sweep"}


@pytest.mark.parametrize(("group", "name"), _all_options())
def test_every_config_file_composes(group: str, name: str) -> None:
    prefix = "+" if group in ADDED_GROUPS else ""
    cfg = compose_config([f"{prefix}{group}={name}"])
    container = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    assert isinstance(container, dict) and {"data", "model", "rasterizer", "trainer"} <= set(container)
    missing = OmegaConf.missing_keys(cfg)
    # The only values a user must always give are where their data lives.
    assert missing <= {"data.scene_dir", "data.dir", "segmenter.path", "segmenter.prompt", "segmenter.checkpoint"}, missing


def test_unknown_option_fails_at_composition() -> None:
    result = subprocess.run([sys.executable, "-m", "moomins.train", "rasterizer=nope", "trainer.max_steps=0"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "nope" in result.stderr


def test_bad_value_fails_with_one_clear_line(tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "moomins.train", "trainer.max_steps=-3",
                             f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "trainer.max_steps must be an integer >= 0" in result.stderr and "Traceback" not in result.stderr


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

    cfg = compose_config([f"+{group}={name}", "rasterizer=torch"])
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

    assert model_config(compose_config(["+ablation=no_mask_loss"])).loss.weights.mask == 0.0
    assert model_config(compose_config(["+ablation=no_gaussian_dropout"])).gaussian_dropout == 0.0
    assert model_config(compose_config(["+ablation=no_far"])).illumination.use_far is False
    assert callbacks_config(compose_config(["+ablation=no_removal"])).instance_removal.enabled is False
    assert model_config(compose_config(["+experiment=demo"])).coarse_to_fine.translation_only is True


@pytest.mark.parametrize(("override", "key"), [("model.lr.means=abc", "model.lr.means"),
                                               ("+model.lr.means_typo=1", "means_typo")])
def test_a_wrong_type_or_key_fails_naming_it_without_a_traceback(override: str, key: str, tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "moomins.train", override, "trainer.max_steps=0",
                             f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and key in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
