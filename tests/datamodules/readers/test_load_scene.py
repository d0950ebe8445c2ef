"""load_scene: registry lookup, OmegaConf configs, third-party readers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from moomins.datamodules.readers import load_scene
from moomins.errors import ConfigError, UnknownNameError
from moomins.registry import SCENE_READERS
from moomins.scene import MultiInstanceScene
from tests.data.fixtures import write_bop_scene


def test_builtin_readers_are_registered() -> None:
    assert {"bop", "folder", "synthetic"} <= set(SCENE_READERS.names())


def test_dictconfig_with_interpolation_and_downscale(tmp_path: Path) -> None:
    fx = write_bop_scene(tmp_path)
    cfg = OmegaConf.create({"root": str(fx.scene_dir.parent),
                            "data": {"reader": "bop", "scene_dir": "${root}/000001", "downscale": 2}})
    scene = load_scene(cfg.data)
    assert (scene.width, scene.height) == (100, 75) and scene.J == 4


def test_unknown_reader_lists_the_known_ones() -> None:
    with pytest.raises(UnknownNameError, match="known scene readers: bop, folder"):
        load_scene({"reader": "nope"})
    with pytest.raises(ConfigError, match="data.reader is required"):
        load_scene({})


def test_a_registered_reader_is_used(monkeypatch: pytest.MonkeyPatch) -> None:
    def tiny(cfg):
        masks = np.zeros((1, 4, 4), bool)
        masks[0, 0:2, 0:2] = True
        return MultiInstanceScene(image=np.zeros((4, 4, 1), np.float32),
                                  K=[[5.0, 0, 1.5], [0, 5.0, 1.5], [0, 0, 1]], visible_masks=masks)

    monkeypatch.setitem(SCENE_READERS._table, "tiny", tiny)
    assert load_scene({"reader": "tiny", "downscale": 2}).width == 2
    monkeypatch.setitem(SCENE_READERS._table, "bad", lambda cfg: "not a scene")
    with pytest.raises(ConfigError, match="not a MultiInstanceScene"):
        load_scene({"reader": "bad"})
