"""Scene readers: config (the Hydra ``data`` group) → :class:`~moomins.scene.MultiInstanceScene`.

Readers are functions ``reader(cfg) -> MultiInstanceScene`` registered in
:data:`moomins.registry.SCENE_READERS` (built in: ``bop``, ``folder``, ``synthetic``; other
packages add theirs through the ``moomins.scene_readers`` entry points). A built-in reader turns
its mapping into its options dataclass (:class:`~.bop.BopOptions`, :class:`~.folder.FolderOptions`,
subclasses of :class:`~.options.ReaderOptions`), the one home of its keys' defaults, which
:mod:`moomins.configs` registers as the ``data`` group's schemas.
:func:`load_scene` picks the reader named by ``cfg.reader`` and applies ``cfg.downscale``.
"""

from __future__ import annotations

from typing import Any, Mapping

from moomins.errors import ConfigError
from moomins.registry import SCENE_READERS
from moomins.scene import MultiInstanceScene

# Importing the modules registers their readers.
from . import bop, folder, synthetic  # noqa: F401
from .bop import BopOptions, read_bop_scene
from .downscale import downscale_K, downscale_scene
from .folder import FolderOptions, read_folder_scene
from .options import ReaderOptions, get_int, get_str, to_dict

__all__ = ["load_scene", "read_bop_scene", "read_folder_scene", "downscale_scene", "downscale_K",
           "ReaderOptions", "BopOptions", "FolderOptions"]


def load_scene(cfg: Mapping[str, Any] | Any) -> MultiInstanceScene:
    """The scene described by ``cfg``: ``reader`` (a registered name), the reader's own keys,
    and ``downscale`` (integer ≥ 1; :class:`ReaderOptions`' default where a plug-in reader's
    config has none) applied after reading.

    Bad input raises :class:`~moomins.errors.SceneError`, bad options
    :class:`~moomins.errors.ConfigError`, both naming the file or key at fault.
    """
    cfg = to_dict(cfg)
    name = get_str(cfg, "reader")
    factor = get_int(cfg, "downscale", ReaderOptions.downscale, minimum=1)
    reader = SCENE_READERS.get(name)
    scene = reader(cfg)
    if not isinstance(scene, MultiInstanceScene):
        raise ConfigError(f"scene reader {name!r} returned {type(scene).__name__}, not a "
                          "MultiInstanceScene")
    return downscale_scene(scene, factor)
