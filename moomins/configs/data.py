"""The ``data`` group: one schema per scene reader.

``conf/data/NAME.yaml`` starts from ``base_NAME`` (:mod:`moomins.configs.store`). The schemas of
every reader are the options classes the readers convert their mapping to
(:mod:`moomins.datamodules.readers`), so each key's default has one home, beside the code that
reads it.
"""

from __future__ import annotations

from moomins.datamodules.readers.bop import BopOptions
from moomins.datamodules.readers.folder import FolderOptions
from moomins.datamodules.readers.synthetic import SyntheticOptions


DATA_SCHEMAS: dict[str, type] = {"bop": BopOptions, "folder": FolderOptions, "synthetic": SyntheticOptions}

__all__ = ["BopOptions", "FolderOptions", "SyntheticOptions", "DATA_SCHEMAS"]
