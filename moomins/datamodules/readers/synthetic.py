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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

from moomins.errors import BackendUnavailableError, ConfigError, SceneError
from moomins.registry import SCENE_READERS
from moomins.scene import MultiInstanceScene

from .bop import read_bop_scene
from .options import ReaderOptions, check_not_empty, check_range, to_schema

MARKER = "moomins_synthetic.json"  # written last: its presence means the cache entry is complete


def default_cache_dir() -> Path:
    """``$MOOMINS_CACHE/synthetic`` if the variable is set, else ``~/.cache/moomins/synthetic``."""
    root = os.environ.get("MOOMINS_CACHE")
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "moomins") / "synthetic"


def cache_key(obj: str, instances: int, width: int, height: int, seed: int, options: Mapping[str, Any]) -> str:
    """The cache folder name of one generated scene."""
    digest = hashlib.sha1(json.dumps(dict(options), sort_keys=True, default=str).encode()).hexdigest()[:10]
    return f"{obj}_{instances}_{width}x{height}_s{seed}_{digest}"


@dataclass
class SyntheticOptions(ReaderOptions):
    """``data=synthetic``: a scene made by moomins.synth, generated into a cache folder once and
    reused (the schema of the config group and the reader's one home of defaults)."""

    reader: str = "synthetic"
    object: str = "die"  # die | metal | box
    instances: int = 20
    width: int = 320
    height: int = 240
    seed: int = 0
    cache_dir: Optional[str] = None  # None: $MOOMINS_CACHE/synthetic, else ~/.cache/moomins/synthetic
    image_id: int = 0  # the bop reader's image, object and visibility filter
    obj_id: int = 1
    visib_fract_min: float = 0.0
    # extra generator options (spp, camera distance, tilt, lighting)
    options: dict[str, Any] = field(default_factory=dict)
    # a scene of the generator's named sets instead (e.g. die40/test/1; python -m moomins.synth.sets
    # --list): its definition replaces object, instances, width, height, seed and options
    set: Optional[str] = None


@SCENE_READERS.register("synthetic")
def read_synthetic(cfg: Mapping[str, Any]) -> MultiInstanceScene:
    """Scene reader of :class:`SyntheticOptions` (``options`` must stay empty with ``set``)."""
    opts = to_schema(cfg, SyntheticOptions, "data")
    for key in ("instances", "width", "height"):
        check_range(f"data.{key}", getattr(opts, key), 1)
    check_range("data.image_id", opts.image_id, 0)
    check_range("data.obj_id", opts.obj_id, 0)
    check_range("data.visib_fract_min", opts.visib_fract_min, 0.0, 1.0)
    check_not_empty("data.cache_dir", opts.cache_dir)
    check_not_empty("data.set", opts.set)
    if opts.set is not None:
        if opts.options:
            raise ConfigError(f"data.set={opts.set} defines the whole scene; leave data.options empty")
        spec = _set_scene(opts.set)
    else:
        spec = dict(obj=opts.object, instances=opts.instances, width=opts.width, height=opts.height,
                    seed=opts.seed, options=dict(opts.options))
    scene_dir = ensure_synthetic_scene(
        cache_dir=Path(opts.cache_dir).expanduser() if opts.cache_dir else default_cache_dir(), **spec)
    return read_bop_scene(scene_dir, image_id=opts.image_id, obj_id=opts.obj_id,
                          visib_fract_min=opts.visib_fract_min)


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
