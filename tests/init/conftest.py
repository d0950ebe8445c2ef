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


def init_config(name: str, *overrides: str) -> Any:
    """The ``init`` node of ``init=NAME`` composed like the command line (its schema's defaults,
    conf/init/NAME.yaml's values), with command-line overrides such as ``init.mapper_runs=1``."""
    from tests.conftest import compose_config

    return compose_config([f"init={name}", *overrides]).init


@pytest.fixture(scope="session")
def sfm_die(die_scene: Any) -> Any:
    from moomins.registry import INITIALISERS

    return INITIALISERS.get("sfm")(die_scene, init_config("sfm"), 0)


@pytest.fixture(scope="session")
def sfm_plain_die(die_scene: Any) -> Any:
    from moomins.registry import INITIALISERS

    return INITIALISERS.get("sfm_plain")(die_scene, init_config("sfm_plain"), 0)
