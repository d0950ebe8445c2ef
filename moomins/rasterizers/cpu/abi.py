"""ctypes signatures of the C functions in the CPU rasterizer library (``raster_api.cpp``), in one
place so that a mismatch between Python and C++ is one diff."""

from __future__ import annotations

import ctypes

_P = ctypes.c_void_p
_I64 = ctypes.c_int64
_INT = ctypes.c_int
_DBL = ctypes.c_double

SIGNATURES: dict[str, tuple[object, list[object]]] = {
    # M, D, W, H, near, far, K (9 double), means, quats, scales, opacities, features, background,
    # nthreads -> handle or null
    "mr_plan_create": (_P, [_I64, _INT, _INT, _INT, _DBL, _DBL, _P, _P, _P, _P, _P, _P, _P, _INT]),
    "mr_plan_free": (None, [_P]),
    "mr_plan_count": (_I64, [_P, _INT]),
    "mr_plan_get": (_INT, [_P, _INT, _P]),
    # handle, 6 outputs -> status
    "mr_plan_forward": (_INT, [_P, *([_P] * 6)]),
    # handle, 6 output grads, 7 input grads -> status
    "mr_plan_backward": (_INT, [_P, *([_P] * 13)]),
    # frees the recycled plans kept for the next call
    "mr_pool_clear": (None, []),
}

# mr_plan_count ids
COUNT_VISIBLE, COUNT_ENTRIES, COUNT_PAIRS = 0, 1, 2
# mr_plan_get ids
GET_VISIBLE, GET_MEANS2D, GET_CENTERS, GET_RAY_TRANSFORMS = 0, 1, 2, 3
GET_NORMALS, GET_RHO_CUT, GET_BBOXES, GET_ORDER = 4, 5, 6, 7


def declare(lib: ctypes.CDLL) -> None:
    """Set argtypes/restype of every function (raises AttributeError when one is missing)."""
    for name, (restype, argtypes) in SIGNATURES.items():
        function = getattr(lib, name)
        function.restype = restype
        function.argtypes = argtypes
