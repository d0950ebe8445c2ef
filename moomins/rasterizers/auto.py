"""The rasterizer alias "auto": the fastest backend that can run here, chosen once and logged.

Order: "gsplat" where CUDA is available and gsplat imports; else the compiled "cpu" backend where
``moomins.rasterizers.cpu.cpu_available()`` says it builds and loads; else "torch" (always works).
Importing this module registers the alias (``RASTERIZERS.alias("auto", choose_backend)``), so
``RASTERIZERS.resolve("auto")`` is the one place that resolves it.
"""

from __future__ import annotations

import importlib
import logging
from typing import Optional

from moomins.rasterizers import gsplat_backend
from moomins.registry import RASTERIZERS

log = logging.getLogger(__name__)

_CHOICE: Optional[tuple[str, str]] = None  # (name, reason), cached after the first call


def _cpu_backend_reason() -> Optional[str]:
    """None when the compiled cpu backend can run, else why not."""
    try:
        module = importlib.import_module("moomins.rasterizers.cpu")
    except ImportError as error:
        return f"the cpu backend is not installed ({error})"
    available = getattr(module, "cpu_available", None)
    if available is None:
        return "the cpu backend has no cpu_available()"
    try:
        return None if available() else "the cpu backend does not build or load here"
    except Exception as error:  # a broken plug-in must not break the choice
        return f"cpu_available() failed ({error.__class__.__name__}: {error})"


def choose_backend(refresh: bool = False) -> str:
    """The name of the backend "auto" stands for; logs the choice and its reason once."""
    global _CHOICE
    if _CHOICE is not None and not refresh:
        return _CHOICE[0]
    gsplat_why = gsplat_backend.gsplat_unavailable_reason()
    if gsplat_why is None:
        choice = ("gsplat", "CUDA is available and gsplat imports")
    else:
        cpu_why = _cpu_backend_reason()
        if cpu_why is None:
            choice = ("cpu", f"gsplat is out ({gsplat_why}); the compiled cpu backend loads")
        else:
            choice = ("torch", f"gsplat is out ({gsplat_why}); {cpu_why}")
    _CHOICE = choice
    log.info("rasterizer=auto chose %r: %s", choice[0], choice[1])
    return choice[0]


RASTERIZERS.alias("auto", choose_backend)

__all__ = ["choose_backend"]
