"""Shared fixtures of the initialisation tests: one generated die scene per session.

The scene (40 dice, 640x480, the default die layout, spp 16 to keep the render short) is
generated once into the synthetic reader's cache ($MOOMINS_CACHE or ~/.cache/moomins) and read
back; the expensive SfM runs on it are computed once per session and shared.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

DIE_SCENE = dict(obj="die", instances=40, width=640, height=480, seed=0, options={"spp": 16})


@pytest.fixture(scope="session")
def die_scene_dir() -> Path:
    from moomins.datamodules.readers.synthetic import default_cache_dir, ensure_synthetic_scene

    return ensure_synthetic_scene(cache_dir=default_cache_dir(), **DIE_SCENE)


@pytest.fixture(scope="session")
def die_scene(die_scene_dir: Path) -> Any:
    from moomins.datamodules.readers import load_scene

    return load_scene({"reader": "bop", "scene_dir": str(die_scene_dir), "image_id": 0, "obj_id": 1})


def init_config(name: str, **overrides: Any) -> Any:
    """conf/init/NAME.yaml with dotted-key overrides."""
    from omegaconf import OmegaConf

    from moomins.train import CONFIG_DIR

    cfg = OmegaConf.load(Path(CONFIG_DIR) / "init" / f"{name}.yaml")
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value)
    return cfg


@pytest.fixture(scope="session")
def sfm_die(die_scene: Any) -> Any:
    from moomins.registry import INITIALISERS

    return INITIALISERS.get("sfm")(die_scene, init_config("sfm"), 0)


@pytest.fixture(scope="session")
def sfm_plain_die(die_scene: Any) -> Any:
    from moomins.registry import INITIALISERS

    return INITIALISERS.get("sfm_plain")(die_scene, init_config("sfm_plain"), 0)
