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
