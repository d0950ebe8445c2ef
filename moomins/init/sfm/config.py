"""What both SfM initialisers read before they start: their config sections and the scene.

``init.features``, ``init.matching``, ``init.mapper``, ... are sections of the ``init`` group;
each becomes a plain dict (:func:`section`) and, for the ones with an options dataclass, that
dataclass with unknown keys rejected by name (:func:`options`). :func:`check_scene` says what
to choose instead when the scene cannot be reconstructed (no masks, fewer than 3 instances).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Mapping, TypeVar

from moomins.datamodules.readers.options import to_dict
from moomins.errors import ConfigError
from moomins.scene import MultiInstanceScene

OptionsT = TypeVar("OptionsT")


def section(cfg: Mapping[str, Any] | None, key: str) -> dict[str, Any]:
    """``cfg[key]`` as a plain dict; {} when the section is absent."""
    return to_dict(cfg.get(key) if cfg is not None else None, f"init.{key}")


def options(cls: type[OptionsT], values: Mapping[str, Any], where: str) -> OptionsT:
    """The options dataclass ``cls`` from ``values``; an unknown key is a ConfigError naming
    ``init.WHERE.KEY`` and the known keys."""
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"unknown option init.{where}.{unknown[0]}; known: {', '.join(sorted(known))}")
    return cls(**values)


def check_scene(scene: MultiInstanceScene, name: str) -> None:
    """Raise a ConfigError saying what to use instead when ``init=NAME`` cannot run on ``scene``."""
    if not scene.has_masks or scene.J == 0:
        raise ConfigError(f"init={name} needs instance masks and {scene.source} has none: choose "
                          "segmenter=classical, segmenter=files or segmenter=sam3")
    if scene.J < 3:
        raise ConfigError(f"init={name} needs at least 3 instances to reconstruct the object, the "
                          f"scene has {scene.J}; use init=gt_noise")
