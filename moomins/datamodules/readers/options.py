"""A config group's mapping → the dataclass of its keys and defaults; errors name ``GROUP.KEY``.

Each option of the groups ``data``, ``init`` and ``segmenter`` has one dataclass, next to the
code that reads it (:class:`ReaderOptions` and its subclasses for the scene readers, the options
classes of :mod:`moomins.init`); :mod:`moomins.configs` registers the same classes as Hydra's
schemas. :func:`to_schema` is the one conversion from a composed node or a plain mapping (a
test's dict, ``load_scene({"reader": "bop", ...})``): unknown keys, values of the wrong type and
missing required values raise :class:`~moomins.errors.ConfigError` naming the key. It lives here,
below both the readers and the initialisers, because imports run downwards (configs → init →
data); :mod:`moomins.configs.store` re-exports it for the other groups. :func:`get_str`
and :func:`get_int` read single keys of a mapping whose schema is not known
(``load_scene``'s ``reader`` and, for a plug-in reader, ``downscale``); :func:`check_range` and
:func:`check_not_empty` check a typed value.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, TypeVar

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, MissingMandatoryValue, OmegaConfBaseException

from moomins.errors import ConfigError

T = TypeVar("T")
_MISSING = object()


@dataclass
class ReaderOptions:
    """The keys of every scene reader's config; :func:`moomins.datamodules.readers.load_scene` reads them."""

    reader: str = MISSING  # a name registered in SCENE_READERS
    downscale: int = 1  # integer factor applied after reading; K scaled with the pixel-centre convention


def to_dict(cfg: Mapping[str, Any] | Any, group: str = "data") -> dict[str, Any]:
    """A plain dict of ``cfg`` (a dict or an OmegaConf DictConfig, interpolations resolved);
    None is empty. ``group`` names the config node in the error for anything else."""
    if cfg is None:
        return {}
    if isinstance(cfg, DictConfig):
        return dict(OmegaConf.to_container(cfg, resolve=True))  # type: ignore[arg-type]
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"the {group} config must be a mapping, got {type(cfg).__name__}")
    return dict(cfg)


def to_schema(node: DictConfig | Mapping[str, Any] | None, schema: type[T], where: str) -> T:
    """``node`` (the composed ``where`` node, a plain mapping, or None for all defaults) as an
    instance of the dataclass ``schema``.

    Unknown keys, values of the wrong type and missing required values raise ConfigError
    naming ``where.key``.
    """
    try:
        if isinstance(node, DictConfig) and OmegaConf.get_type(node) is schema:
            # Composed from the schema: its values were type-checked as they were set; only a
            # key that Hydra force-added (``+key=...``) can be wrong.
            check_keys(node, schema, where)
            return OmegaConf.to_object(node)  # type: ignore[return-value]
        merged = OmegaConf.merge(OmegaConf.structured(schema), to_dict(node, where))
        return OmegaConf.to_object(merged)  # type: ignore[return-value]
    except ConfigKeyError as error:
        raise _unknown_key_error(f"{where}.{error.full_key}", error.object_type) from None
    except MissingMandatoryValue as error:
        raise _required_error(f"{where}.{error.full_key}") from None
    except OmegaConfBaseException as error:
        raise _type_error(f"{where}.{error.full_key}", error) from None


def unknown_keys(node: DictConfig, where: str = "") -> list[str]:
    """The dotted keys in ``node`` (recursively) that are not fields of their node's dataclass schema."""
    found: list[str] = []
    fields = _field_names(OmegaConf.get_type(node))
    for key in node.keys():
        path = f"{where}.{key}" if where else str(key)
        if fields is not None and key not in fields:
            found.append(path)
            continue
        child = node._get_node(key)  # the node itself: no interpolation is resolved
        if isinstance(child, DictConfig):
            found.extend(unknown_keys(child, path))
    return found


def check_keys(node: DictConfig, schema: type, where: str) -> None:
    """ConfigError naming the first key of ``node`` (typed by ``schema``) that its schema does not have."""
    unknown = [key for key in unknown_keys(node) if key != "hydra" and not key.startswith("hydra.")]
    if unknown:
        parent = unknown[0].rpartition(".")[0]
        owner = OmegaConf.get_type(OmegaConf.select(node, parent)) if parent else schema
        raise _unknown_key_error(f"{where}.{unknown[0]}" if where else unknown[0], owner)


def _field_names(schema: Any) -> set[str] | None:
    return {f.name for f in dataclasses.fields(schema)} if dataclasses.is_dataclass(schema) else None


def _unknown_key_error(path: str, schema: Any) -> ConfigError:
    where = path.rpartition(".")[0]
    known = sorted(_field_names(schema) or ())
    return ConfigError(f"unknown keys [{path!r}]; the known keys of {where or 'the config'}: {known}")


def _required_error(path: str) -> ConfigError:
    return ConfigError(f"{path} is required (set it on the command line: {path}=...)")


def _type_error(path: str, error: OmegaConfBaseException) -> ConfigError:
    """``PATH must be TYPE, got VALUE``; None for a key that is not optional: required."""
    owner, key = error.object_type, path.rpartition(".")[2]
    types = {f.name: f.type for f in dataclasses.fields(owner)} if dataclasses.is_dataclass(owner) else {}
    value = getattr(error, "value", None)
    if value is None and types:
        return _required_error(path)
    if key not in types:
        return ConfigError(f"{path}: {str(error.msg).splitlines()[0]}")
    expected = types[key]  # the annotation as written (the option modules postpone annotations)
    name = expected if isinstance(expected, str) else getattr(expected, "__name__", str(expected))
    return ConfigError(f"{path} must be {name}, got {value!r}")


def check_range(path: str, value: float, low: float | None = None, high: float | None = None) -> None:
    """ConfigError unless ``low <= value <= high`` (a bound that is None does not apply)."""
    if (low is not None and value < low) or (high is not None and value > high):
        if high is None:
            raise ConfigError(f"{path} must be >= {low}, got {value}")
        raise ConfigError(f"{path} must lie in [{low}, {high}], got {value}")


def check_not_empty(path: str, value: str | None) -> None:
    """ConfigError for a string option set to "" (a path that would name the working folder)."""
    if value == "":
        raise ConfigError(f"{path} must be a non-empty string, got ''")


def get_str(cfg: Mapping[str, Any], key: str, default: Any = _MISSING) -> str | None:
    """``cfg[key]`` as a string (``None`` allowed only as the default)."""
    value = _get(cfg, key, default)
    if value is None:
        return None
    if not isinstance(value, str):
        raise ConfigError(f"data.{key} must be a non-empty string, got {value!r}")
    check_not_empty(f"data.{key}", value)
    return value


def get_int(cfg: Mapping[str, Any], key: str, default: Any = _MISSING, minimum: int | None = None) -> int:
    """``cfg[key]`` as an int ≥ ``minimum``; bools and floats with a fraction are rejected."""
    value = _get(cfg, key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ConfigError(f"data.{key} must be an integer, got {value!r}")
    try:
        number = int(value)
        if isinstance(value, float) and number != value:
            raise ValueError
    except ValueError:
        raise ConfigError(f"data.{key} must be an integer, got {value!r}") from None
    check_range(f"data.{key}", number, minimum)
    return number


def _get(cfg: Mapping[str, Any], key: str, default: Any) -> Any:
    value = cfg.get(key, default)
    # "???" is OmegaConf's marker of a mandatory value nobody set.
    if value is _MISSING or value == "???" or (value is None and default is _MISSING):
        raise _required_error(f"data.{key}")
    return value
