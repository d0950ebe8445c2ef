"""The schemas in Hydra's ConfigStore, and the checks that turn a composed config into typed objects.

Every config group maps to one dataclass, stored under the name ``base_<option>`` (``base_model``,
``base_bop``, ``base_gt_noise``, ...) so that a YAML file names its schema in its defaults list::

    defaults:
      - base_model
      - _self_

Hydra then rejects a value of the wrong type (``model.lr.means=abc``) while composing, naming
the key. A key added with ``+`` is force-added by Hydra even to a typed node, so
:func:`check_config` (the first thing ``python -m moomins.train`` runs) and :func:`to_schema`
reject keys that are not fields of the node's schema.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from moomins.configs.callbacks import CallbacksConfig
from moomins.configs.data import DATA_SCHEMAS
from moomins.configs.initialisation import INIT_SCHEMAS, SEGMENTER_SCHEMAS
from moomins.configs.model import ModelConfig
from moomins.configs.run import RasterizerConfig, TrainConfig, TrainerConfig
from moomins.errors import ConfigError

T = TypeVar("T")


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


def unknown_keys(node: DictConfig, where: str = "") -> list[str]:
    """The dotted keys in ``node`` (recursively) that are not fields of their node's dataclass schema."""
    found: list[str] = []
    schema = OmegaConf.get_type(node)
    fields = _field_names(schema)
    for key in node.keys():
        path = f"{where}.{key}" if where else str(key)
        if fields is not None and key not in fields:
            found.append(path)
            continue
        child = node._get_node(key)  # the node itself: no interpolation is resolved
        if isinstance(child, DictConfig):
            found.extend(unknown_keys(child, path))
    return found


def _field_names(schema: Any) -> set[str] | None:
    return {f.name for f in dataclasses.fields(schema)} if dataclasses.is_dataclass(schema) else None


def _unknown_key_error(path: str, schema: Any) -> ConfigError:
    where, _, key = path.rpartition(".")
    known = sorted(_field_names(schema) or ())
    return ConfigError(f"{where or 'the config'}: unknown keys [{key!r}]; known: {known}")


def _check_keys(node: DictConfig, schema: type, where: str) -> None:
    """ConfigError naming the first key of ``node`` (typed by ``schema``) that its schema does not have."""
    unknown = [key for key in unknown_keys(node) if key != "hydra" and not key.startswith("hydra.")]
    if unknown:
        parent = unknown[0].rpartition(".")[0]
        owner = OmegaConf.get_type(OmegaConf.select(node, parent)) if parent else schema
        raise _unknown_key_error(f"{where}.{unknown[0]}" if where else unknown[0], owner)


def check_config(cfg: DictConfig) -> None:
    """ConfigError naming the first key of the composed ``cfg`` that its schema does not have."""
    _check_keys(cfg, TrainConfig, "")


def to_schema(node: DictConfig | Mapping[str, Any], schema: type[T], where: str) -> T:
    """``node`` (the composed ``where`` node, or a plain mapping) as an instance of the dataclass ``schema``.

    Unknown keys and values of the wrong type raise ConfigError naming ``where.key``.
    """
    if isinstance(node, DictConfig) and OmegaConf.get_type(node) is schema:
        # Composed from the schema: its values were type-checked as they were set; only a key
        # that Hydra force-added (``+key=...``) can be wrong.
        _check_keys(node, schema, where)
        return OmegaConf.to_object(node)  # type: ignore[return-value]
    values = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node)
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), values))  # type: ignore[return-value]
    except ConfigKeyError as error:
        raise _unknown_key_error(f"{where}.{error.full_key}", error.object_type) from None
    except OmegaConfBaseException as error:
        raise ConfigError(f"{where}.{error.full_key}: {str(error.msg).splitlines()[0]}") from None


__all__ = ["register_schemas", "check_config", "to_schema", "unknown_keys"]
