"""The ``data`` group: one schema per scene reader, the only home of the readers' config defaults.

``conf/data/NAME.yaml`` starts from ``base_NAME`` (:mod:`moomins.configs.store`). The readers
(:mod:`moomins.datamodules.readers`) receive the composed mapping, as plain values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from omegaconf import MISSING


@dataclass
class BopDataConfig:
    """``data=bop``: a BOP scene folder (single-sensor or XYZ-IBD multi-sensor layout)."""

    reader: str = "bop"
    scene_dir: str = MISSING
    image_id: int = 0
    obj_id: int = 1
    sensor: str = "auto"  # auto | single | xyz
    visib_fract_min: float = 0.0  # instances less visible than this are left out
    models_dir: Optional[str] = None  # None: scene_dir/models, then the dataset's models folder
    masks: str = "gt"  # masks from mask/ (amodal) + mask_visib/ (visible)
    downscale: int = 1  # integer factor; K is scaled with the pixel-centre convention


@dataclass
class FolderDataConfig:
    """``data=folder``: the user's own photo, image.(png|jpg) + camera.(json|yaml) [+ masks/ [+ amodal/]]."""

    reader: str = "folder"
    dir: str = MISSING
    image: Optional[str] = None  # None: the folder's image.(png|jpg)
    downscale: int = 1


@dataclass
class SyntheticDataConfig:
    """``data=synthetic``: a scene made by moomins.synth, generated into a cache folder once and reused."""

    reader: str = "synthetic"
    object: str = "die"  # die | metal | box
    instances: int = 20
    width: int = 320
    height: int = 240
    seed: int = 0
    cache_dir: Optional[str] = None  # None: $MOOMINS_CACHE/synthetic, else ~/.cache/moomins/synthetic
    image_id: int = 0
    obj_id: int = 1
    visib_fract_min: float = 0.0
    downscale: int = 1
    # extra generator options (spp, camera distance, tilt, lighting)
    options: dict[str, Any] = field(default_factory=dict)
    # a scene of the generator's named sets instead (e.g. die40/test/1; python -m moomins.synth.sets --list)
    set: Optional[str] = None


DATA_SCHEMAS: dict[str, type] = {"bop": BopDataConfig, "folder": FolderDataConfig, "synthetic": SyntheticDataConfig}

__all__ = ["BopDataConfig", "FolderDataConfig", "SyntheticDataConfig", "DATA_SCHEMAS"]
