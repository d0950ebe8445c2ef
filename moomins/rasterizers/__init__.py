"""2DGS rasterizer backends behind one functional contract (see ``base.py``)."""

from moomins.rasterizers.base import RasterOutput, Rasterizer, get_rasterizer

__all__ = ["RasterOutput", "Rasterizer", "get_rasterizer"]
