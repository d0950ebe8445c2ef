"""The ``synthetic`` scene reader: generate a BOP scene with ``moomins.synth`` (cached), read it.

The scene is written once to ``cache_dir/<object>_<instances>_<W>x<H>_s<seed>_<hash>``, the hash
covering the generator ``options``; later runs read the cached copy. ``set`` names a scene of
the generator's scene sets instead (``die40/test/1``, see ``python -m moomins.synth.sets``). Generation goes to a
temporary folder renamed into place when complete, so an interrupted run leaves no half scene
and two concurrent runs do not read each other's partial output.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping

from moomins.errors import BackendUnavailableError, ConfigError, SceneError
from moomins.registry import SCENE_READERS
from moomins.scene import MultiInstanceScene

from .bop import read_bop_scene
from .options import get_float, get_int, get_str, to_dict

MARKER = "moomins_synthetic.json"  # written last: its presence means the cache entry is complete


def default_cache_dir() -> Path:
    """``$MOOMINS_CACHE/synthetic`` if the variable is set, else ``~/.cache/moomins/synthetic``."""
    root = os.environ.get("MOOMINS_CACHE")
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "moomins") / "synthetic"


def cache_key(obj: str, instances: int, width: int, height: int, seed: int, options: Mapping[str, Any]) -> str:
    """The cache folder name of one generated scene."""
    digest = hashlib.sha1(json.dumps(dict(options), sort_keys=True, default=str).encode()).hexdigest()[:10]
    return f"{obj}_{instances}_{width}x{height}_s{seed}_{digest}"


@SCENE_READERS.register("synthetic")
def read_synthetic(cfg: Mapping[str, Any]) -> MultiInstanceScene:
    """Scene reader for ``object`` ("die"), ``instances`` (20), ``width`` (320), ``height`` (240),
    ``seed`` (0), ``cache_dir`` (None: :func:`default_cache_dir`), ``options`` ({}: passed to
    the generator) and the bop reader's ``image_id`` (0), ``obj_id`` (1), ``visib_fract_min`` (0.0).

    ``set`` (None), e.g. ``die40/test/1``: a scene of ``moomins.synth.sets``, whose definition
    then replaces object, instances, width, height, seed and options (options must stay empty)."""
    cfg = to_dict(cfg)
    options = cfg.get("options") or {}
    if not isinstance(options, Mapping):
        raise ConfigError(f"data.options must be a mapping of generator options, got {options!r}")
    cache_dir = get_str(cfg, "cache_dir", None)
    set_name = get_str(cfg, "set", None)
    if set_name is not None:
        if options:
            raise ConfigError(f"data.set={set_name} defines the whole scene; leave data.options empty")
        spec = _set_scene(set_name)
    else:
        spec = dict(obj=get_str(cfg, "object", "die"), instances=get_int(cfg, "instances", 20, minimum=1),
                    width=get_int(cfg, "width", 320, minimum=1), height=get_int(cfg, "height", 240, minimum=1),
                    seed=get_int(cfg, "seed", 0), options=dict(options))
    scene_dir = ensure_synthetic_scene(
        cache_dir=Path(cache_dir).expanduser() if cache_dir else default_cache_dir(), **spec)
    return read_bop_scene(scene_dir, image_id=get_int(cfg, "image_id", 0, minimum=0),
                          obj_id=get_int(cfg, "obj_id", 1, minimum=0),
                          visib_fract_min=get_float(cfg, "visib_fract_min", 0.0, low=0.0, high=1.0))


def ensure_synthetic_scene(obj: str, instances: int, width: int, height: int, seed: int,
                           cache_dir: Path, options: dict[str, Any]) -> Path:
    """The BOP scene folder of these settings, generating it into the cache when absent."""
    out = cache_dir / cache_key(obj, instances, width, height, seed, options)
    if (out / MARKER).is_file():
        return _scene_dir(out)
    generate = _generator()
    tmp = cache_dir / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        written = Path(generate(obj, instances, width, height, seed, tmp, **options)).resolve()
        try:
            relative = written.relative_to(tmp.resolve())
        except ValueError:
            raise SceneError(f"moomins.synth.generate_scene wrote {written}, outside its output "
                             f"folder {tmp}") from None
        (tmp / MARKER).write_text(json.dumps({"scene": str(relative), "object": obj,
                                              "instances": instances, "width": width,
                                              "height": height, "seed": seed, "options": options},
                                             default=str, indent=1))
        if out.exists():  # a stale, incomplete entry from an older crash (no marker)
            shutil.rmtree(out, ignore_errors=True)
        try:
            os.replace(tmp, out)
        except OSError:  # another process finished first: use its copy
            if not (out / MARKER).is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return _scene_dir(out)


def _set_scene(name: str) -> dict[str, Any]:
    """``ensure_synthetic_scene``'s arguments for the set scene ``name``."""
    try:
        sets = importlib.import_module("moomins.synth.sets")
    except ImportError:
        raise BackendUnavailableError(f"data.set={name} needs moomins.synth.sets, which this install lacks") from None
    options = dict(sets.scene(name).options)
    return dict(obj=options.pop("object"), instances=options.pop("instances"), width=options.pop("width"),
                height=options.pop("height"), seed=options.pop("seed"), options=options)


def _scene_dir(out: Path) -> Path:
    try:
        relative = json.loads((out / MARKER).read_text())["scene"]
    except (OSError, ValueError, KeyError):
        raise SceneError(f"corrupt cache entry {out / MARKER}: delete {out} to regenerate") from None
    return out / relative


def _generator() -> Any:
    try:
        module = importlib.import_module("moomins.synth")
        return module.generate_scene
    except (ImportError, AttributeError):
        raise BackendUnavailableError(
            "the synthetic reader needs moomins.synth.generate_scene, which this install lacks: "
            "use data=bop with a generated scene instead"
        ) from None
