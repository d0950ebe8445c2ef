"""The schemas in Hydra's ConfigStore, and the checks that turn a composed config into typed objects.

Every config group maps to one dataclass, stored under the name ``base_<option>`` (``base_model``,
``base_bop``, ``base_gt_noise``, ...) so that a YAML file names its schema in its defaults list::

    defaults:
      - base_model
      - _self_

Hydra then rejects a value of the wrong type (``model.lr.means=abc``) while composing, naming
the key. A key added with ``+`` is force-added by Hydra even to a typed node, so
:func:`check_config` (the first thing ``python -m moomins.train`` runs) and :func:`to_schema`
reject keys that are not fields of the node's schema. Both are defined with the readers'
options (:mod:`moomins.datamodules.readers.options`), below the initialisers and the readers
that convert their own groups with them, and re-exported here.
"""

from __future__ import annotations

from omegaconf import DictConfig

from moomins.configs.callbacks import CallbacksConfig
from moomins.configs.data import DATA_SCHEMAS
from moomins.configs.initialisation import INIT_SCHEMAS, SEGMENTER_SCHEMAS
from moomins.configs.model import ModelConfig
from moomins.configs.run import RasterizerConfig, TrainConfig, TrainerConfig
from moomins.datamodules.readers.options import check_keys, to_schema, unknown_keys


def register_schemas() -> None:
    """Store every schema in Hydra's ConfigStore (idempotent; ``moomins.train`` calls it on import)."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    store.store(name="base_train", node=TrainConfig)
    store.store(group="model", name="base_model", node=ModelConfig)
    store.store(group="callbacks", name="base_callbacks", node=CallbacksConfig)
    store.store(group="trainer", name="base_trainer", node=TrainerConfig)
    store.store(group="rasterizer", name="base_rasterizer", node=RasterizerConfig)
    for group, schemas in (("data", DATA_SCHEMAS), ("init", INIT_SCHEMAS), ("segmenter", SEGMENTER_SCHEMAS)):
        for name, schema in schemas.items():
            store.store(group=group, name=f"base_{name}", node=schema)


def check_config(cfg: DictConfig) -> None:
    """ConfigError naming the first key of the composed ``cfg`` that its schema does not have."""
    check_keys(cfg, TrainConfig, "")


__all__ = ["register_schemas", "check_config", "to_schema", "unknown_keys"]
