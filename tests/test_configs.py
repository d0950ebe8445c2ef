"""Every config file in conf/ composes (real Hydra), and the command line validates it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
