"""The named scene sets: held-out test splits, valid options, layouts that fit, reuse, --list."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from moomins.errors import ConfigError
from moomins.synth import layout, sets
from moomins.synth.generate import _model, _poses
from moomins.synth.options import make_options


def _values(items: list[sets.SetScene], key: str) -> list:
    return [sets.resolved_options(sc)[key] for sc in items]


def _light(sc: sets.SetScene) -> tuple | None:
    o = sets.resolved_options(sc)
    return None if o["lighting"] == "uniform" else (o["light_azimuth"], o["light_elevation"])


def test_every_set_has_three_valid_scenes_with_unique_folders() -> None:
    names = sets.set_names()
    assert len(names) == 10 and {n.split("/")[0] for n in names} == {"die40", "metal", "die8", "box", "demo"}
    everything = sets.scenes("all")
    assert len(everything) == 30
    for name in names:
        assert len(sets.scenes(name)) == 3
    assert len({sc.name for sc in everything}) == 30
    assert sets.scenes("box") == sets.scenes("box/dev") + sets.scenes("box/test")
    for sc in everything:  # the options validate and every scene has its own seed
        assert sets.resolved_options(sc)["variant"] == "scalar_rgb"
    assert len(set(_values(everything, "seed"))) == 30


@pytest.mark.parametrize("kind", list(sets.KINDS))
def test_the_test_split_shares_no_seed_print_light_or_camera_with_dev(kind: str) -> None:
    dev, test = sets.scenes(f"{kind}/dev"), sets.scenes(f"{kind}/test")
    for key in ("seed", "print", "distance", "tilt", "focal"):
        assert not set(_values(dev, key)) & set(_values(test, key)), key
        assert len(set(_values(dev + test, key))) == 6, f"{key}: every scene its own"
    lights_dev, lights_test = {_light(sc) for sc in dev} - {None}, {_light(sc) for sc in test} - {None}
    assert lights_test and not lights_dev & lights_test
    rot_dev, rot_test = set(_values(dev, "env_rotation")), set(_values(test, "env_rotation"))
    assert not (rot_dev - {0.0}) & rot_test
    assert all(s < 200 for s in _values(dev, "seed")) and all(s >= 200 for s in _values(test, "seed"))
    assert all(p < 10 for p in _values(dev, "print")) and all(p >= 10 for p in _values(test, "print"))
    for split in (dev, test):
        assert len(set(_values(split, "lighting"))) >= 2
        assert all(0 <= t <= 25 for t in _values(split, "tilt"))


def test_test_prints_are_never_developed_on_for_the_same_object() -> None:
    everything = sets.scenes("all")
    for obj in ("die", "metal", "box"):
        of = [sc for sc in everything if sc.options["object"] == obj]
        dev = {sets.resolved_options(sc)["print"] for sc in of if sc.split == "dev"}
        test = {sets.resolved_options(sc)["print"] for sc in of if sc.split == "test"}
        assert dev and test and not dev & test, obj


def test_kinds_are_what_the_issues_ask_for() -> None:
    for sc in sets.scenes("all"):
        o = sets.resolved_options(sc)
        size = (o["width"], o["height"])
        expected = {"die40": (40, (640, 480)), "die8": (8, (640, 480)), "box": (22, (640, 480)),
                    "demo": (20, (320, 240))}
        if sc.kind == "metal":
            assert 20 <= o["instances"] <= 30 and size == (640, 480) and o["shape"] in ("nut", "bushing")
        else:
            assert (o["instances"], size) == expected[sc.kind], sc.name
    metal_test = sets.scenes("metal/test")
    assert sum(sc.options["shape"] == "bushing" for sc in metal_test) >= 2
    assert all(sc.options["side"] == 0.0 and 0.3 <= sc.options["flip"] <= 0.45 for sc in sets.scenes("box"))


def test_demo_dev_scene_zero_is_the_demo_experiment_scene() -> None:
    from tests.conftest import compose_config

    data = compose_config(["+experiment=demo"]).data
    demo = sets.scenes("demo/dev")[0]
    wanted = make_options(out=".", object=data.object, instances=data.instances, width=data.width,
                          height=data.height, seed=data.seed, variant="scalar_rgb", **dict(data.options))
    assert sets.resolved_options(demo) == json.loads(json.dumps({k: v for k, v in wanted.to_json().items()
                                                                 if k not in ("out", "overwrite")}))


def test_every_scene_lays_out() -> None:
    """The instances of every scene fit its view (the layout raises when they do not)."""
    for sc in sets.scenes("all"):
        o = make_options(out=".", **sc.options)
        K = layout.intrinsics(o.width, o.height, o.focal)
        poses = _poses(o, _model(o), K, layout.floor_frame(o.distance, o.tilt), np.random.default_rng([o.seed, 0]))
        assert len(poses) == o.instances, sc.name


def _tiny(index: int = 0, **options) -> sets.SetScene:
    base = dict(object="die", instances=3, width=96, height=72, seed=7, spp=1, max_depth=2, variant="scalar_rgb",
                distance=350.0, print=index)
    return sets.SetScene("die8", "dev", index, {**base, **options})


def test_ensure_renders_once_then_reuses_and_rerenders_changed_options(tmp_path: Path) -> None:
    scene = _tiny()
    folder, seconds = sets.ensure(scene, tmp_path)
    assert seconds is not None and folder == tmp_path / "die8" / "dev" / "00_p0-studio-d350-t0"
    assert sets.is_current(folder, scene)
    stamp = (folder / "rgb" / "000000.png").stat().st_mtime_ns
    assert sets.ensure(scene, tmp_path) == (folder, None)
    assert (folder / "rgb" / "000000.png").stat().st_mtime_ns == stamp
    brighter = _tiny(light=1.5)  # same folder name, other options: rendered again
    assert not sets.is_current(folder, brighter)
    again, seconds = sets.ensure(brighter, tmp_path)
    assert again == folder and seconds is not None and sets.is_current(folder, brighter)


def test_ensure_refuses_a_folder_that_is_not_a_generated_scene(tmp_path: Path) -> None:
    scene = _tiny()
    folder = tmp_path / "die8" / "dev" / scene.folder
    folder.mkdir(parents=True)
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not a generated scene"):
        sets.ensure(scene, tmp_path)
    assert (folder / "notes.txt").read_text() == "mine"


def test_render_writes_the_index_and_reports_each_scene(tmp_path: Path, capsys) -> None:
    assert sets._render([_tiny(0), _tiny(1)], tmp_path) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum("rendered in" in line for line in lines) == 2
    index = json.loads((tmp_path / "sets.json").read_text())
    assert sorted(index["sets"]) == sorted(sets.set_names())
    row = index["sets"]["die40/test"][1]
    assert row["options"] == sets.resolved_options(sets.scenes("die40/test")[1])
    assert row["folder"] == sets.scenes("die40/test")[1].folder
    assert sets._render([_tiny(0)], tmp_path) == 0
    assert "reused" in capsys.readouterr().out


def test_cli_list_and_errors(capsys) -> None:
    assert sets.main(["all", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 30 and lines[0].startswith("die40/dev/00_") and "seed 101" in lines[0]
    assert sets.main(["metal/test", "--list"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 3 and "bushing" in out
    assert sets.main(["die9", "--list"]) == 2
    assert "unknown scene set 'die9'" in capsys.readouterr().err
    assert sets.main(["die40/dev"]) == 2
    assert "out=DIR is required" in capsys.readouterr().err
    assert sets.main(["die40/dev", "spp=4", "out=/tmp/x"]) == 2
    assert "usage:" in capsys.readouterr().err
