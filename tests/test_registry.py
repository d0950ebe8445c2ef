"""Registries: decorator, unknown-name message, duplicate names, entry-point plug-ins."""

from __future__ import annotations

import types
from importlib import metadata

import pytest

from moomins import registry as registry_module
from moomins.errors import ConfigError, UnknownNameError
from moomins.registry import REGISTRIES, Registry


def test_register_and_get() -> None:
    reg = Registry("widget", "moomins.test_widgets")

    @reg.register("spoon")
    def spoon() -> str:
        return "spoon"

    assert reg.get("spoon") is spoon
    assert "spoon" in reg
    assert reg.names() == ["spoon"]


def test_unknown_name_lists_known_names() -> None:
    reg = Registry("widget", "moomins.test_widgets")
    reg.add("fork", object())
    reg.add("knife", object())
    with pytest.raises(UnknownNameError) as info:
        reg.get("spork")
    message = str(info.value)
    assert "unknown widget 'spork'" in message
    assert "fork, knife" in message


def test_same_name_twice_is_an_error_unless_same_object() -> None:
    reg = Registry("widget", "moomins.test_widgets")
    thing = object()
    reg.add("a", thing)
    reg.add("a", thing)  # re-registering the same object (module re-import) is harmless
    with pytest.raises(ConfigError, match="two widgets are registered as 'a'"):
        reg.add("a", object())


def _fake_entry_points(monkeypatch: pytest.MonkeyPatch, group: str, eps: list) -> None:
    real = metadata.entry_points

    def fake(**kwargs):  # noqa: ANN003, ANN202
        if kwargs.get("group") == group:
            return eps
        return real(**kwargs)

    monkeypatch.setattr(registry_module.metadata, "entry_points", fake)


def test_entry_point_object_is_registered_under_its_name(monkeypatch: pytest.MonkeyPatch) -> None:
    def plugin_backend() -> str:
        return "plugged"

    ep = types.SimpleNamespace(name="plugged", value="pkg:plugin_backend", load=lambda: plugin_backend)
    _fake_entry_points(monkeypatch, "moomins.test_plugins", [ep])
    reg = Registry("widget", "moomins.test_plugins")
    assert reg.get("plugged") is plugin_backend


def test_entry_point_module_registers_through_its_decorators(monkeypatch: pytest.MonkeyPatch) -> None:
    reg = Registry("widget", "moomins.test_plugins")

    def load_module() -> types.ModuleType:
        module = types.ModuleType("third_party_plugin")
        reg.add("from_module", "registered-by-import")
        return module

    ep = types.SimpleNamespace(name="third_party_plugin", value="third_party_plugin", load=load_module)
    _fake_entry_points(monkeypatch, "moomins.test_plugins", [ep])
    assert reg.names() == ["from_module"]


def test_broken_entry_point_is_skipped_with_a_warning(monkeypatch: pytest.MonkeyPatch, caplog) -> None:  # noqa: ANN001
    def broken() -> None:
        raise ImportError("missing dependency")

    ep = types.SimpleNamespace(name="broken", value="broken:thing", load=broken)
    _fake_entry_points(monkeypatch, "moomins.test_plugins", [ep])
    reg = Registry("widget", "moomins.test_plugins")
    reg.add("ok", object())
    with caplog.at_level("WARNING"):
        assert reg.names() == ["ok"]
    assert "missing dependency" in caplog.text


def test_every_registry_has_its_own_group() -> None:
    groups = [r.group for r in REGISTRIES.values()]
    assert len(set(groups)) == len(groups)
    assert all(g.startswith("moomins.") for g in groups)
