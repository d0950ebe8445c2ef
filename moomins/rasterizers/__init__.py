"""2DGS rasterizer backends behind one functional contract (see ``base.py``).

``get_rasterizer(name)`` returns the backend registered as ``name`` in
``moomins.registry.RASTERIZERS``; ``resolve_name(name)`` says which backend a name stands for.

    base.py            the contract: ``Rasterizer`` (the call), ``RasterInputs`` (the same call as
                       one value), ``RasterOutput`` + ``RasterMeta``, ``functional``, ``check_inputs``
    projection.py      ray transforms, normals, centres, footprint boxes (shared, autograd)
    torch/             "torch": exact, CPU and CUDA, plain torch (``torch/__init__`` lists its modules)
    cpu/               "cpu": compiled C++/OpenMP via ctypes (``abi.py``: the checked C structs)
    gsplat_backend.py  "gsplat": CUDA, ``gsplat.rasterization_2dgs`` mapped onto the contract
    auto.py            the alias "auto": the fastest of them that runs here, chosen once
"""

from moomins.rasterizers.base import (
    RasterInputs,
    RasterMeta,
    RasterOutput,
    Rasterizer,
    get_rasterizer,
    resolve_name,
)

__all__ = ["RasterInputs", "RasterMeta", "RasterOutput", "Rasterizer", "get_rasterizer", "resolve_name"]
