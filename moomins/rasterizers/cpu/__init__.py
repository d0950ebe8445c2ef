"""The ``cpu`` rasterizer backend: the 2DGS contract of ``base.py`` with compiled C++/OpenMP
compositing (``raster_*.cpp``), built on first use and cached.

Modules: ``function`` (the registered ``rasterize_cpu`` and its autograd Function), ``abi`` (the
ctypes structs of the C ABI, ``raster_abi.h``), ``build`` (compile, cache, load).
"""

from __future__ import annotations

from moomins.errors import BackendUnavailableError
from moomins.rasterizers.cpu.build import load_library
from moomins.rasterizers.cpu.function import rasterize_cpu


def cpu_available() -> bool:
    """Whether the compiled library builds (or is cached) and loads here. Never raises."""
    try:
        load_library()
    except BackendUnavailableError:
        return False
    return True


__all__ = ["cpu_available", "rasterize_cpu"]
