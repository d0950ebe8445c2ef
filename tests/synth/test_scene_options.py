"""Each generator option changes what it should in a scene, and nothing else."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from moomins.errors import ConfigError
from moomins.synth import generate_scene
from moomins.synth.options import parse_args

# max_depth=2 is direct light only: a pixel that sees no instance keeps its value whatever
# the instances' print or finish, so "nothing else changed" can be tested exactly.
TINY = dict(width=160, height=120, spp=4, max_depth=2, variant="scalar_rgb", seed=2)
ROUND = {"die": dict(object="die", instances=5, distance=400.0), "box": dict(object="box", instances=4, distance=400.0),
         "metal": dict(object="metal", instances=6)}


def _scene(root: Path, name: str, **options) -> dict:
    out = generate_scene(out=root / name, **{**TINY, **options})
    n = len(json.loads((out / "scene_gt.json").read_text())["0"])
    read = lambda p: cv2.imread(str(out / p), cv2.IMREAD_UNCHANGED)  # noqa: E731
    return {
        "rgb": read("rgb/000000.png").astype(int),
        "depth": read("depth/000000.png"),
        "amodal": np.stack([read(f"mask/000000_{j:06d}.png") for j in range(n)]) > 0,
        "gt": (out / "scene_gt.json").read_text(),
        "info": json.loads((out / "models" / "models_info.json").read_text())["1"],
    }


def _same_geometry(a: dict, b: dict) -> None:
    assert a["gt"] == b["gt"]
    assert np.array_equal(a["depth"], b["depth"]) and np.array_equal(a["amodal"], b["amodal"])


def _outside(s: dict) -> np.ndarray:
    """Pixels whose whole footprint misses every instance (the masks sample pixel centres)."""
    union = s["amodal"].any(0).astype(np.uint8)
    return cv2.dilate(union, np.ones((3, 3), np.uint8)) == 0


@pytest.mark.parametrize("kind", ["die", "box", "metal"])
def test_print_changes_only_the_instances(tmp_path: Path, kind: str) -> None:
    a = _scene(tmp_path, "a", **ROUND[kind])
    b = _scene(tmp_path, "b", print=3, **ROUND[kind])
    _same_geometry(a, b)
    out = _outside(a)
    assert np.array_equal(a["rgb"][out], b["rgb"][out])
    inside = a["amodal"].any(0)
    assert np.abs(a["rgb"][inside] - b["rgb"][inside]).mean() > 10


def test_bushing_is_another_part_of_the_same_size(tmp_path: Path) -> None:
    nut = _scene(tmp_path, "nut", **ROUND["metal"])
    bushing = _scene(tmp_path, "bushing", shape="bushing", **ROUND["metal"])
    assert bushing["gt"] != nut["gt"] and not np.array_equal(bushing["amodal"], nut["amodal"])
    assert bushing["info"]["size_z"] == pytest.approx(26.0) and nut["info"]["size_z"] == pytest.approx(19.0)
    assert bushing["info"]["symmetries_discrete"] == [] and len(bushing["info"]["symmetries_continuous"]) == 1


def test_size_scales_the_instances_in_the_image(tmp_path: Path) -> None:
    small = _scene(tmp_path, "small", **ROUND["die"])
    big = _scene(tmp_path, "big", size=1.3, **ROUND["die"])
    assert big["info"]["diameter"] == pytest.approx(1.3 * small["info"]["diameter"])
    ratio = big["amodal"].sum((1, 2)).mean() / small["amodal"].sum((1, 2)).mean()
    assert 1.3 ** 2 * 0.85 < ratio < 1.3 ** 2 * 1.15


def _halves(rgb: np.ndarray, out: np.ndarray) -> tuple[float, float]:
    grey = rgb.mean(-1)
    w = grey.shape[1]
    left, right = out.copy(), out.copy()
    left[:, w // 2:] = False
    right[:, :w // 2] = False
    return float(grey[left].mean()), float(grey[right].mean())


def test_light_azimuth_moves_the_key_light_and_not_the_geometry(tmp_path: Path) -> None:
    common = dict(ROUND["die"], lighting="area", light_elevation=25.0)
    east = _scene(tmp_path, "east", light_azimuth=0.0, **common)
    west = _scene(tmp_path, "west", light_azimuth=180.0, **common)
    _same_geometry(east, west)
    out = _outside(east)
    e_left, e_right = _halves(east["rgb"], out)
    w_left, w_right = _halves(west["rgb"], out)
    # Azimuth 0 stands on the image's right: that side of the floor is the brighter one.
    assert e_right > e_left + 5 and w_left > w_right + 5


def test_the_original_light_place_in_azimuth_and_elevation(tmp_path: Path) -> None:
    """Unset light_azimuth/elevation is the place (0.5, -0.35, 1.4) x distance, on the side the
    seed draws: the same place given as angles renders the same image."""
    common = dict(ROUND["die"], lighting="area")
    side = np.random.default_rng([TINY["seed"], 1]).choice([-1, 1])  # area: no environment draws first
    azimuth = float(np.degrees(np.arctan2(-0.35, 0.5 * side)))
    elevation = float(np.degrees(np.arctan2(1.4, np.hypot(0.5, 0.35))))
    default = _scene(tmp_path, "default", **common)
    given = _scene(tmp_path, "given", light_azimuth=azimuth, light_elevation=elevation, **common)
    other = _scene(tmp_path, "other", light_azimuth=azimuth + 90, light_elevation=elevation, **common)
    assert np.abs(default["rgb"] - given["rgb"]).max() <= 1
    assert np.abs(default["rgb"] - other["rgb"]).mean() > 2


def test_env_rotation_turns_the_environment(tmp_path: Path) -> None:
    a = _scene(tmp_path, "a", **ROUND["metal"])  # metal mirrors the environment's windows
    b = _scene(tmp_path, "b", env_rotation=90.0, **ROUND["metal"])
    full = _scene(tmp_path, "full", env_rotation=360.0, **ROUND["metal"])
    _same_geometry(a, b)
    inside = a["amodal"].any(0)
    assert np.abs(a["rgb"][inside] - b["rgb"][inside]).mean() > 5
    assert np.abs(a["rgb"] - full["rgb"]).max() <= 1


def test_explicit_defaults_reproduce_every_file(tmp_path: Path) -> None:
    a = generate_scene(out=tmp_path / "a", **TINY, **ROUND["die"])
    b = generate_scene(out=tmp_path / "b", **TINY, **ROUND["die"], print=0, shape="dodecahedron", size=1.0,
                       light_azimuth=None, light_elevation=None, env_rotation=0.0)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != "synth.json")
    assert len(files) > 10
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


@pytest.mark.parametrize("argv, needle", [
    (["print=-1"], "print= must be >= 0"),
    (["shape=bushing"], "shape= must be one of dodecahedron for object=die"),
    (["object=metal", "shape=washer"], "shape= must be one of nut, bushing"),
    (["size=9"], "size= must lie in"),
    (["light_elevation=5"], "light_elevation= must lie in [10, 90]"),
    (["light_azimuth=400"], "light_azimuth= must lie in"),
    (["lighting=uniform", "light_azimuth=30"], "lighting=uniform has no key light"),
    (["lighting=area", "env_rotation=30"], "only lighting=studio has"),
    (["light_azimuth=east"], "bad value light_azimuth='east'"),
])
def test_new_options_are_validated(argv: list[str], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        parse_args(argv + ["out=/tmp/x"])


def test_new_options_parse() -> None:
    o = parse_args(["object=metal", "shape=bushing", "print=4", "size=0.8", "light_azimuth=-30",
                    "light_elevation=none", "env_rotation=45", "out=/tmp/x"])
    assert (o.shape, o.print, o.size, o.light_azimuth, o.light_elevation, o.env_rotation) == \
        ("bushing", 4, 0.8, -30.0, None, 45.0)
    assert parse_args(["object=box", "out=/tmp/x"]).shape == "pack"
