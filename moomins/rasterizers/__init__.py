"""2DGS rasterizer backends behind one functional contract (see ``base.py``).

``get_rasterizer(name)`` returns the backend registered as ``name``: "torch" (exact, CPU and
CUDA, ``torch_backend``), "cpu" (compiled C++/OpenMP, ``cpu/``), "gsplat" (CUDA,
``gsplat_backend``) or "auto" (``auto.choose_backend``: the fastest that runs here).
"""

from moomins.rasterizers.base import RasterInputs, RasterOutput, Rasterizer, get_rasterizer, resolve_name

__all__ = ["RasterInputs", "RasterOutput", "Rasterizer", "get_rasterizer", "resolve_name"]
