"""The ``data`` group: one schema per scene reader.

``conf/data/NAME.yaml`` starts from ``base_NAME`` (:mod:`moomins.configs.store`). The schemas of
``bop`` and ``folder`` are the options classes their readers convert their mapping to
(:mod:`moomins.datamodules.readers`), so each key's default has one home, beside the code that
reads it. ``synthetic``'s schema is still defined here; its reader reads the same defaults by
hand (``readers/synthetic.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from moomins.datamodules.readers.bop import BopOptions
from moomins.datamodules.readers.folder import FolderOptions
from moomins.datamodules.readers.options import ReaderOptions


@dataclass
class SyntheticDataConfig(ReaderOptions):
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
    # extra generator options (spp, camera distance, tilt, lighting)
    options: dict[str, Any] = field(default_factory=dict)


DATA_SCHEMAS: dict[str, type] = {"bop": BopOptions, "folder": FolderOptions, "synthetic": SyntheticDataConfig}

__all__ = ["BopOptions", "FolderOptions", "SyntheticDataConfig", "DATA_SCHEMAS"]
