"""The "torch" backend: an exact 2DGS rasterizer in plain torch (CPU and CUDA).

Modules, in the order a call runs them:
    backend    the registered function ``rasterize_torch``: projection, per-surfel parameters,
               the autograd Function around compositing
    binning    per 4x4 tile the surfels whose exact footprint reaches it, in compositing order
    composite  front-to-back compositing of the tile lists, and its recomputing backward
    pairs      the per-pair arithmetic of one block (tiles x list entries x tile pixels)
    parallel   chunks of tiles on CPU worker threads, and the intra-op thread gate

The package is named after its backend, not after the library: every module here imports the
real ``torch`` with an absolute ``import torch`` (Python 3 never resolves that to a sibling).
"""

from moomins.rasterizers.torch.backend import rasterize_torch

__all__ = ["rasterize_torch"]
