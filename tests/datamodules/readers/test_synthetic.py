"""The synthetic reader: cache folder naming, generate-once, atomic cache entries."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

from moomins.datamodules.readers import load_scene
from moomins.datamodules.readers.synthetic import cache_key, default_cache_dir
from moomins.errors import BackendUnavailableError
from moomins.synth import sets
from tests.data.fixtures import write_bop_scene


@pytest.fixture
def fake_synth(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """Replace moomins.synth by a generator writing a fixture scene; records its calls."""
    calls: list[dict] = []

    def generate_scene(obj, instances, width, height, seed, out, **options):
        calls.append(dict(obj=obj, instances=instances, width=width, height=height, seed=seed,
                          out=Path(out), options=options))
        return write_bop_scene(Path(out), width=width, height=height).scene_dir

    module = types.ModuleType("moomins.synth")
    module.generate_scene = generate_scene
    monkeypatch.setitem(sys.modules, "moomins.synth", module)
    return calls


def test_generates_once_then_reads_the_cache(tmp_path: Path, fake_synth: list[dict]) -> None:
    cfg = {"reader": "synthetic", "object": "box", "instances": 4, "width": 200, "height": 150,
           "seed": 3, "cache_dir": str(tmp_path), "options": {"lighting": "soft"}}
    scene = load_scene(cfg)
    assert scene.J == 4 and scene.units == "mm" and scene.mesh is not None
    assert len(fake_synth) == 1 and fake_synth[0]["options"] == {"lighting": "soft"}
    key = cache_key("box", 4, 200, 150, 3, {"lighting": "soft"})
    assert key.startswith("box_4_200x150_s3_")
    assert scene.source.startswith(str(tmp_path / key))
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
    again = load_scene(cfg)
    assert len(fake_synth) == 1 and again.J == 4
    load_scene({**cfg, "options": {"lighting": "hard"}})  # other options → another entry
    assert len(fake_synth) == 2


def test_failed_generation_leaves_no_cache_entry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("renderer crashed")

    module = types.ModuleType("moomins.synth")
    module.generate_scene = broken
    monkeypatch.setitem(sys.modules, "moomins.synth", module)
    with pytest.raises(RuntimeError):
        load_scene({"reader": "synthetic", "cache_dir": str(tmp_path)})
    assert list(tmp_path.iterdir()) == []


def test_missing_generator_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "moomins.synth", types.ModuleType("moomins.synth"))
    with pytest.raises(BackendUnavailableError, match="moomins.synth.generate_scene"):
        load_scene({"reader": "synthetic", "cache_dir": str(tmp_path)})


def test_default_cache_dir_follows_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("MOOMINS_CACHE", str(tmp_path))
    assert default_cache_dir() == tmp_path / "synthetic"
    monkeypatch.delenv("MOOMINS_CACHE")
    assert default_cache_dir() == Path.home() / ".cache" / "moomins" / "synthetic"


def test_real_generator_scene_matches_the_gt_mesh_after_downscale(tmp_path: Path) -> None:
    """moomins.synth writes, the bop reader reads, downscale keeps K and masks consistent."""
    pytest.importorskip("mitsuba")
    from moomins.eval.silhouette import mesh_silhouette

    cfg = {"reader": "synthetic", "object": "box", "instances": 3, "width": 192, "height": 144,
           "seed": 1, "cache_dir": str(tmp_path), "options": {"spp": 1, "distance": 350.0}}
    for factor in (1, 2):
        scene = load_scene({**cfg, "downscale": factor})
        assert scene.J == 3 and scene.mesh is not None
        ious = []
        for j in range(scene.J):
            projected = mesh_silhouette(scene.mesh.vertices, scene.mesh.faces, scene.K,
                                        scene.gt_R[j], scene.gt_t[j], scene.height, scene.width)
            mask = scene.amodal_masks[j]
            ious.append((projected & mask).sum() / (projected | mask).sum())
        # Objects of a few hundred pixels (close camera): boundary rounding costs a few %.
        assert min(ious) > (0.98 if factor == 1 else 0.85) and np.mean(ious) > (0.99 if factor == 1 else 0.9)


def test_a_set_scene_is_generated_with_the_set_s_definition(tmp_path: Path, fake_synth: list[dict],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "moomins.synth.sets", sets)  # beside the fake generator
    cfg = {"reader": "synthetic", "cache_dir": str(tmp_path), "object": "box", "instances": 3,
           "set": "die8/test/01_p15-studio-d660-t20"}
    scene = load_scene(cfg)
    (call,) = fake_synth
    wanted = dict(sets.scene("die8/test/1").options)
    assert (call["obj"], call["instances"], call["width"], call["height"], call["seed"]) == \
        ("die", 8, 640, 480, 222)
    assert call["options"] == {k: v for k, v in wanted.items()
                               if k not in ("object", "instances", "width", "height", "seed")}
    assert (scene.width, scene.height) == (640, 480)
    load_scene({**cfg, "set": "die8/test/1"})  # by index: the same cache entry
    assert len(fake_synth) == 1


def test_a_set_scene_takes_no_options_and_must_exist(tmp_path: Path) -> None:
    from moomins.errors import ConfigError

    base = {"reader": "synthetic", "cache_dir": str(tmp_path)}
    with pytest.raises(ConfigError, match="leave data.options empty"):
        load_scene({**base, "set": "die40/dev/0", "options": {"spp": 4}})
    with pytest.raises(ConfigError, match="unknown set scene 'die40/dev/7'"):
        load_scene({**base, "set": "die40/dev/7"})
    assert list(tmp_path.iterdir()) == []
