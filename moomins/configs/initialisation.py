"""The ``init`` and ``segmenter`` groups: one schema per option, the options class its code reads.

Each initialiser and segmenter (:mod:`moomins.init`) turns its mapping into its own dataclass
(:func:`moomins.datamodules.readers.options.to_schema`), so those dataclasses are the schemas
registered here, and their fields' defaults (with a comment each) the only home of the groups'
defaults: ``conf/init/*.yaml`` and ``conf/segmenter/*.yaml`` hold only the option's name and what
differs. The classes stay beside the code that reads them, as imports run downwards (configs →
init).
"""

from __future__ import annotations

from moomins.init.priors.gt_noise import GtNoiseOptions
from moomins.init.segmentation.classical import ClassicalOptions
from moomins.init.segmentation.files import FilesOptions
from moomins.init.segmentation.sam3 import Sam3Options
from moomins.init.segmentation.segmenters import GtOptions
from moomins.init.sfm.colmap_baseline import SfmPlainOptions
from moomins.init.sfm.initialiser import SfmOptions

INIT_SCHEMAS: dict[str, type] = {"gt_noise": GtNoiseOptions, "sfm": SfmOptions, "sfm_plain": SfmPlainOptions}
SEGMENTER_SCHEMAS: dict[str, type] = {"gt": GtOptions, "files": FilesOptions, "classical": ClassicalOptions,
                                      "sam3": Sam3Options}

__all__ = ["INIT_SCHEMAS", "SEGMENTER_SCHEMAS"]
