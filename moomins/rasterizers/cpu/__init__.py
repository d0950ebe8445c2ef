"""The ``cpu`` rasterizer backend: the 2DGS contract of ``base.py`` with compiled C++/OpenMP
compositing (``raster_*.cpp``), built on first use and cached (see ``build.py``)."""

from __future__ import annotations

from typing import Optional

from torch import Tensor

from moomins.errors import BackendUnavailableError
from moomins.rasterizers.base import RasterOutput
from moomins.registry import RASTERIZERS


def cpu_available() -> bool:
    """Whether the compiled library builds (or is cached) and loads here. Never raises."""
    from moomins.rasterizers.cpu.build import load_library

    try:
        load_library()
    except BackendUnavailableError:
        return False
    return True


@RASTERIZERS.register("cpu")
def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    K: Tensor,
    width: int,
    height: int,
    background: Optional[Tensor] = None,
    near: float = 0.01,
    far: float = 1e10,
) -> RasterOutput:
    """See :func:`moomins.rasterizers.cpu.function.rasterize_cpu`."""
    from moomins.rasterizers.cpu.function import rasterize_cpu

    return rasterize_cpu(means, quats, scales, opacities, features, K, width, height, background, near, far)


__all__ = ["cpu_available", "rasterize"]
