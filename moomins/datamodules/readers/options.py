"""Typed access to a reader's config (the Hydra ``data`` group), with messages naming ``data.KEY``."""

from __future__ import annotations

from typing import Any, Mapping

from moomins.errors import ConfigError

_MISSING = object()


def to_dict(cfg: Mapping[str, Any] | Any, group: str = "data") -> dict[str, Any]:
    """A plain dict of ``cfg`` (a dict or an OmegaConf DictConfig, interpolations resolved);
    None is empty. ``group`` names the config node in the error for anything else (the
    segmenter and the initialisers read their groups with this too)."""
    if cfg is None:
        return {}
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return dict(OmegaConf.to_container(cfg, resolve=True))  # type: ignore[arg-type]
    except ImportError:  # omegaconf is a dependency, but plain dicts need nothing
        pass
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"the {group} config must be a mapping, got {type(cfg).__name__}")
    return dict(cfg)


def get_str(cfg: Mapping[str, Any], key: str, default: Any = _MISSING) -> str | None:
    """``cfg[key]`` as a string (``None`` allowed only as the default)."""
    value = _get(cfg, key, default)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise ConfigError(f"data.{key} must be a non-empty string, got {value!r}")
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
    if minimum is not None and number < minimum:
        raise ConfigError(f"data.{key} must be >= {minimum}, got {number}")
    return number


def get_float(cfg: Mapping[str, Any], key: str, default: Any = _MISSING,
              low: float | None = None, high: float | None = None) -> float:
    """``cfg[key]`` as a float in [low, high]."""
    value = _get(cfg, key, default)
    try:
        if isinstance(value, bool):
            raise ValueError
        number = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"data.{key} must be a number, got {value!r}") from None
    if (low is not None and number < low) or (high is not None and number > high):
        raise ConfigError(f"data.{key} must lie in [{low}, {high}], got {number}")
    return number


def _get(cfg: Mapping[str, Any], key: str, default: Any) -> Any:
    value = cfg.get(key, default)
    # "???" is OmegaConf's marker of a mandatory value nobody set.
    if value is _MISSING or value == "???" or (value is None and default is _MISSING):
        raise ConfigError(f"data.{key} is required (set it on the command line: data.{key}=...)")
    return value
