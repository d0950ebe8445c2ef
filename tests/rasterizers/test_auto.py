"""get_rasterizer("auto"), the registry's aliases that resolve it, and the registry's answers for
rasterizer names."""

from __future__ import annotations

import logging
import sys
import types

import pytest

from moomins.errors import ConfigError, UnknownNameError
from moomins.rasterizers import auto, get_rasterizer, resolve_name
from moomins.rasterizers import gsplat_backend
from moomins.registry import RASTERIZERS, Registry


@pytest.fixture(autouse=True)
def _fresh_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(auto, "_CHOICE", None)


def _cpu_module(monkeypatch: pytest.MonkeyPatch, available) -> None:
    module = types.ModuleType("moomins.rasterizers.cpu")
    if available is not None:
        module.cpu_available = available  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "moomins.rasterizers.cpu", module)


def test_gsplat_first_where_cuda_and_gsplat(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gsplat_backend, "gsplat_unavailable_reason", lambda: None)
    _cpu_module(monkeypatch, lambda: True)
    assert auto.choose_backend() == "gsplat"


@pytest.mark.parametrize("available, expected", [
    (lambda: True, "cpu"),
    (lambda: False, "torch"),
    (None, "torch"),  # a cpu package without cpu_available()
])
def test_cpu_then_torch(monkeypatch: pytest.MonkeyPatch, available, expected: str) -> None:
    monkeypatch.setattr(gsplat_backend, "gsplat_unavailable_reason", lambda: "no CUDA device is available")
    _cpu_module(monkeypatch, available)
    assert auto.choose_backend() == expected


def test_cpu_backend_absent_or_broken_falls_back_to_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gsplat_backend, "gsplat_unavailable_reason", lambda: "no CUDA device is available")
    monkeypatch.setitem(sys.modules, "moomins.rasterizers.cpu", None)  # import raises ImportError
    assert auto.choose_backend() == "torch"

    def broken() -> bool:
        raise RuntimeError("compiler exploded")

    _cpu_module(monkeypatch, broken)
    assert auto.choose_backend(refresh=True) == "torch"


def test_choice_is_logged_once_with_its_reason(monkeypatch: pytest.MonkeyPatch,
                                               caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(gsplat_backend, "gsplat_unavailable_reason", lambda: "no CUDA device is available")
    _cpu_module(monkeypatch, lambda: False)
    with caplog.at_level(logging.INFO, logger="moomins.rasterizers.auto"):
        assert auto.choose_backend() == "torch"
        assert auto.choose_backend() == "torch"
    records = [r for r in caplog.records if r.name == "moomins.rasterizers.auto"]
    assert len(records) == 1
    assert "torch" in records[0].getMessage() and "no CUDA" in records[0].getMessage()


def test_get_rasterizer_auto_and_unknown_names(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(auto, "_CHOICE", ("torch", "test"))
    from moomins.rasterizers.torch.backend import rasterize_torch

    assert get_rasterizer("auto") is rasterize_torch
    with pytest.raises(UnknownNameError) as info:
        get_rasterizer("opengl")
    assert "torch" in str(info.value) and "gsplat" in str(info.value)


def test_auto_is_an_alias_resolved_in_the_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(auto, "_CHOICE", ("cpu", "test"))
    assert RASTERIZERS.resolve("auto") == "cpu" and resolve_name("auto") == "cpu"
    assert RASTERIZERS.get("auto") is RASTERIZERS.get("cpu")
    assert resolve_name("torch") == "torch" and resolve_name("opengl") == "opengl"
    assert "auto" in RASTERIZERS and RASTERIZERS.aliases() == ["auto"]
    assert "auto" not in RASTERIZERS.names()  # not a part: a benchmark over names() runs each once


def test_registry_alias_choice_is_made_at_lookup() -> None:
    reg = Registry("widget", "moomins.test_widgets")
    spoon, fork = object(), object()
    reg.add("spoon", spoon)
    reg.add("fork", fork)
    choice = ["spoon"]
    reg.alias("best", lambda: choice[0])
    assert reg.get("best") is spoon
    choice[0] = "fork"
    assert reg.resolve("best") == "fork" and reg.get("best") is fork
    choice[0] = "spork"  # an alias choosing an unknown part fails like an unknown name
    with pytest.raises(UnknownNameError, match="unknown widget 'spork'.*best, fork, spoon"):
        reg.get("best")


def test_registry_alias_and_part_cannot_share_a_name() -> None:
    reg = Registry("widget", "moomins.test_widgets")
    reg.add("spoon", object())
    with pytest.raises(ConfigError, match="already"):
        reg.alias("spoon", lambda: "spoon")
    reg.alias("best", lambda: "spoon")
    with pytest.raises(ConfigError, match="alias"):
        reg.add("best", object())
