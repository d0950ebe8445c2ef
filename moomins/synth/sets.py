"""Named sets of synthetic scenes: develop on a ``dev`` split, report on a held-out ``test`` split.

``python -m moomins.synth.sets NAME out=DIR [--list]`` renders (or, with --list, lists) the
scenes of NAME: ``all``, a kind (``die40``), or ``KIND/SPLIT`` (``die40/dev``). Each scene is a
BOP scene folder ``DIR/KIND/SPLIT/NN_<description>/`` written by the generator; a folder whose
``synth.json`` records the same options is reused, so re-running is cheap. ``DIR/sets.json``
lists every scene of every set with its options.

Kinds (all 640x480 but the demo):

- ``die40``: 40 dice; ``die8``: 8 dice (the paper's sparse-view case);
- ``metal``: a pile of 20-28 nuts or flanged bushings that occlude each other;
- ``box``: 22 candy packs lying flat, 30-45 % upside down;
- ``demo``: 20 dice at 320x240 near 340 mm; dev scene 00 is the ``+experiment=demo`` scene.

Each scene has its own seed, print, lighting preset and key-light direction, environment turn,
camera distance, tilt and focal length and floor colour. The test split never uses a seed,
print, light, distance or tilt that the dev split of its kind uses (dev seeds < 200 and prints
< 10, test seeds >= 200 and prints >= 10), so results on it are held out.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from moomins.errors import ConfigError, run_command
from moomins.synth.generate import FORMAT_VERSION, generate_scene
from moomins.synth.options import make_options

KINDS: dict[str, dict[str, Any]] = {
    "die40": dict(object="die", instances=40, width=640, height=480),
    "metal": dict(object="metal", width=640, height=480),
    "die8": dict(object="die", instances=8, width=640, height=480),
    "box": dict(object="box", instances=22, width=640, height=480, side=0.0),
    "demo": dict(object="die", instances=20, width=320, height=240),
}
SPLITS = ("dev", "test")
# Pinned so that a set is the same scenes on every machine (auto would pick LLVM where it runs).
COMMON: dict[str, Any] = dict(variant="scalar_rgb")

_GREY, _COOL, _WARM = (0.42, 0.40, 0.36), (0.33, 0.35, 0.38), (0.50, 0.46, 0.40)
_SLATE, _SAND, _MOSS = (0.36, 0.36, 0.39), (0.47, 0.43, 0.35), (0.30, 0.32, 0.28)


def _light(lighting: str, azimuth: float | None = None, elevation: float | None = None,
           env_rotation: float = 0.0) -> dict[str, Any]:
    """The lighting options of one scene: a preset, its key light's direction, its environment's turn."""
    out: dict[str, Any] = {"lighting": lighting}
    if azimuth is not None:
        out.update(light_azimuth=azimuth, light_elevation=elevation)
    if env_rotation:
        out["env_rotation"] = env_rotation
    return out


def _cam(distance: float, tilt: float, focal: float = 750.0, floor: tuple = _GREY) -> dict[str, Any]:
    return {"distance": distance, "tilt": tilt, "focal": focal, "floor": floor}


# Per kind and split, the options that make each scene its own (on top of KINDS and COMMON).
_VARIATIONS: dict[str, dict[str, list[dict[str, Any]]]] = {
    "die40": {
        "dev": [
            dict(seed=101, print=0, **_light("studio", -35.0, 65.0), **_cam(600.0, 0.0)),
            dict(seed=102, print=1, **_light("area", 140.0, 45.0), **_cam(680.0, 15.0, 780.0, _COOL)),
            dict(seed=103, print=2, **_light("uniform"), **_cam(620.0, 25.0, 720.0, _WARM)),
        ],
        "test": [
            dict(seed=201, print=11, **_light("area", 30.0, 55.0), **_cam(580.0, 10.0, 730.0, _SLATE)),
            dict(seed=202, print=12, **_light("studio", -150.0, 40.0, 130.0), **_cam(720.0, 20.0, 800.0, _SAND)),
            dict(seed=203, print=13, **_light("studio", 95.0, 70.0, 250.0), **_cam(650.0, 5.0, 760.0, _MOSS)),
        ],
    },
    "metal": {
        "dev": [
            dict(seed=111, print=0, shape="nut", instances=24, **_light("studio", -35.0, 65.0), **_cam(600.0, 0.0)),
            dict(seed=112, print=1, shape="bushing", instances=20, **_light("area", 140.0, 45.0),
                 **_cam(520.0, 15.0, 780.0, _COOL)),
            dict(seed=113, print=2, shape="bushing", instances=28, **_light("studio", 60.0, 35.0, 90.0),
                 **_cam(700.0, 25.0, 720.0, _WARM)),
        ],
        "test": [
            dict(seed=211, print=11, shape="bushing", instances=22, **_light("area", 30.0, 55.0),
                 **_cam(560.0, 10.0, 730.0, _SLATE)),
            dict(seed=212, print=12, shape="nut", instances=26, **_light("studio", -150.0, 40.0, 130.0),
                 **_cam(650.0, 20.0, 800.0, _SAND)),
            dict(seed=213, print=13, shape="bushing", instances=24, **_light("studio", 95.0, 70.0, 250.0),
                 **_cam(740.0, 5.0, 760.0, _MOSS)),
        ],
    },
    "die8": {
        "dev": [
            dict(seed=121, print=3, **_light("studio", -35.0, 65.0), **_cam(600.0, 0.0)),
            dict(seed=122, print=4, **_light("area", 140.0, 45.0), **_cam(480.0, 15.0, 780.0, _COOL)),
            dict(seed=123, print=5, **_light("uniform"), **_cam(720.0, 25.0, 720.0, _WARM)),
        ],
        "test": [
            dict(seed=221, print=14, **_light("area", 30.0, 55.0), **_cam(540.0, 10.0, 730.0, _SLATE)),
            dict(seed=222, print=15, **_light("studio", -150.0, 40.0, 130.0), **_cam(660.0, 20.0, 800.0, _SAND)),
            dict(seed=223, print=16, **_light("studio", 95.0, 70.0, 250.0), **_cam(750.0, 5.0, 760.0, _MOSS)),
        ],
    },
    "box": {
        "dev": [
            dict(seed=131, print=0, flip=0.3, **_light("studio", -35.0, 65.0), **_cam(600.0, 0.0)),
            dict(seed=132, print=1, flip=0.4, **_light("area", 140.0, 45.0), **_cam(680.0, 15.0, 780.0, _COOL)),
            dict(seed=133, print=2, flip=0.35, **_light("uniform"), **_cam(640.0, 25.0, 720.0, _WARM)),
        ],
        "test": [
            dict(seed=231, print=11, flip=0.4, **_light("area", 30.0, 55.0), **_cam(620.0, 10.0, 730.0, _SLATE)),
            dict(seed=232, print=12, flip=0.45, **_light("studio", -150.0, 40.0, 130.0),
                 **_cam(720.0, 20.0, 800.0, _SAND)),
            dict(seed=233, print=13, flip=0.35, **_light("studio", 95.0, 70.0, 250.0),
                 **_cam(660.0, 5.0, 760.0, _MOSS)),
        ],
    },
    "demo": {
        "dev": [
            dict(seed=0, distance=340.0),  # exactly the +experiment=demo scene
            dict(seed=141, print=6, **_light("area", 140.0, 45.0), **_cam(370.0, 10.0, 760.0, _COOL)),
            dict(seed=142, print=7, **_light("studio", 60.0, 35.0, 90.0), **_cam(400.0, 20.0, 730.0, _WARM)),
        ],
        "test": [
            dict(seed=241, print=17, **_light("area", 30.0, 55.0), **_cam(360.0, 5.0, 740.0, _SLATE)),
            dict(seed=242, print=18, **_light("studio", -150.0, 40.0, 130.0), **_cam(385.0, 15.0, 770.0, _SAND)),
            dict(seed=243, print=19, **_light("uniform"), **_cam(410.0, 25.0, 720.0, _MOSS)),
        ],
    },
}


@dataclass(frozen=True)
class SetScene:
    """One scene of a set: where it goes and the generator options (all but ``out``)."""

    kind: str
    split: str
    index: int
    options: dict[str, Any]

    @property
    def folder(self) -> str:
        """``NN_<description>``: index, part (metal), print, lighting, distance and tilt."""
        o = self.options
        part = f"{o['shape']}-" if o["object"] == "metal" else ""
        return (f"{self.index:02d}_{part}p{o.get('print', 0)}-{o.get('lighting', 'studio')}"
                f"-d{o['distance']:.0f}-t{o.get('tilt', 0.0):.0f}")

    @property
    def name(self) -> str:
        return f"{self.kind}/{self.split}/{self.folder}"


def set_names() -> list[str]:
    """Every ``KIND/SPLIT``."""
    return [f"{kind}/{split}" for kind in KINDS for split in SPLITS]


def scenes(name: str) -> list[SetScene]:
    """The scenes of ``name``: 'all', a kind or 'KIND/SPLIT'. Raises ConfigError for another name."""
    kind, _, split = name.partition("/")
    if name == "all":
        pairs = [(k, s) for k in KINDS for s in SPLITS]
    elif kind in KINDS and (split in SPLITS or not split):
        pairs = [(kind, split)] if split else [(kind, s) for s in SPLITS]
    else:
        raise ConfigError(f"unknown scene set {name!r}; choose all, a kind ({', '.join(KINDS)}) "
                          f"or KIND/SPLIT ({', '.join(set_names())})")
    return [SetScene(k, s, i, {**KINDS[k], **COMMON, **variation})
            for k, s in pairs for i, variation in enumerate(_VARIATIONS[k][s])]


def scene(name: str) -> SetScene:
    """One scene: 'KIND/SPLIT/N' with N its index or its folder name ('die40/test/1',
    'die40/test/01_p12-studio-d720-t20'). Raises ConfigError for another name."""
    group, _, which = name.rpartition("/")
    if group.count("/") == 1:
        for sc in scenes(group):
            if which in (str(sc.index), sc.folder):
                return sc
    raise ConfigError(f"unknown set scene {name!r}: expected KIND/SPLIT/N, N an index or a folder "
                      f"(python -m moomins.synth.sets all --list shows them)")


def table(items: list[SetScene]) -> list[dict[str, Any]]:
    """``sets.json`` rows: each scene's name, folder and full generator options (defaults
    filled in, ``out`` and ``overwrite`` left out)."""
    return [{"name": sc.name, "kind": sc.kind, "split": sc.split, "folder": sc.folder,
             "options": resolved_options(sc)} for sc in items]


def resolved_options(scene: SetScene) -> dict[str, Any]:
    """The scene's options as the generator records them in ``synth.json`` (JSON types)."""
    opts = make_options(out=".", **scene.options).to_json()
    del opts["out"], opts["overwrite"]
    return json.loads(json.dumps(opts))


def is_current(folder: Path, scene: SetScene) -> bool:
    """Whether ``folder`` holds this scene: its synth.json records the same options and format."""
    try:
        meta = json.loads((folder / "synth.json").read_text())
        recorded = dict(meta["options"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
    recorded.pop("out", None)
    recorded.pop("overwrite", None)
    return meta.get("format_version") == FORMAT_VERSION and recorded == resolved_options(scene)


def ensure(scene: SetScene, root: Path) -> tuple[Path, float | None]:
    """The scene's folder under ``root``, rendered unless it is already there; returns the
    folder and the seconds spent rendering (None: reused). A folder that holds another scene
    of the generator's is replaced; any other non-empty folder is an error."""
    folder = root / scene.kind / scene.split / scene.folder
    if is_current(folder, scene):
        return folder, None
    if folder.is_dir() and any(folder.iterdir()) and not (folder / "synth.json").is_file():
        raise ConfigError(f"{folder} exists and is not a generated scene; move it away")
    t0 = time.perf_counter()
    generate_scene(out=folder, overwrite=True, **scene.options)
    return folder, time.perf_counter() - t0


def write_index(root: Path) -> Path:
    """``root/sets.json``: every scene of every set with its options."""
    root.mkdir(parents=True, exist_ok=True)
    path = root / "sets.json"
    doc = {"generator": "moomins.synth.sets", "sets": {n: table(scenes(n)) for n in set_names()}}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def _describe(o: dict[str, Any]) -> str:
    light = o["lighting"]
    if o["light_azimuth"] is not None:
        light += f" az {o['light_azimuth']:g} el {o['light_elevation']:g}"
    if o["env_rotation"]:
        light += f" env {o['env_rotation']:g}"
    part = f" {o['shape']}" if o["object"] == "metal" else ""
    return (f"{o['object']}{part} x{o['instances']} {o['width']}x{o['height']} seed {o['seed']} print {o['print']} "
            f"| {light} | d {o['distance']:g} tilt {o['tilt']:g} f {o['focal']:g} "
            f"floor {','.join(f'{c:g}' for c in o['floor'])}")


def main(argv: list[str] | None = None) -> int:
    """``NAME out=DIR [--list]``; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or any(a in ("-h", "--help", "help") for a in argv):
        print(__doc__.strip())
        print("sets:", ", ".join(set_names()))
        return 0
    listing = "--list" in argv
    names = [a for a in argv if a != "--list" and "=" not in a]
    outs = [a.partition("=")[2] for a in argv if a.startswith("out=")]
    def run() -> int:
        others = [a for a in argv if "=" in a and not a.startswith("out=")]
        if len(names) != 1 or others or len(outs) > 1:
            raise ConfigError("usage: python -m moomins.synth.sets NAME out=DIR [--list]")
        items = scenes(names[0])
        if listing:
            for sc in items:
                print(f"{sc.name:44s} {_describe(resolved_options(sc))}")
            return 0
        if not outs:
            raise ConfigError("out=DIR is required to render (or pass --list)")
        return _render(items, Path(outs[0]))

    return run_command(run)

def _render(items: list[SetScene], root: Path) -> int:
    index = write_index(root)
    total = 0.0
    for sc in items:
        _, seconds = ensure(sc, root)
        total += seconds or 0.0
        state = "reused" if seconds is None else f"rendered in {seconds:.1f} s"
        print(f"{sc.name:44s} {state}", flush=True)
    print(f"{len(items)} scenes under {root} ({total:.0f} s rendering); index: {index}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
