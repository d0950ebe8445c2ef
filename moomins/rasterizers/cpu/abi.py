"""The C ABI of the CPU rasterizer library (``raster_abi.h``, ``raster_api.cpp``) in ctypes, in one
place so that a mismatch between Python and C++ is one diff.

Each of ``mr_plan_create``, ``mr_plan_forward`` and ``mr_plan_backward`` takes one struct
(:class:`PlanInputs`, :class:`ForwardOutputs`, :class:`BackwardGrads`) that mirrors its C twin
field for field. Its first field, ``struct_size``, is ``ctypes.sizeof`` of the Python layout; the
library refuses any other size (``STATUS_STRUCT_SIZE``). Before a tensor's pointer is written
into a struct, :func:`checked_pointer` checks dtype, device, contiguity and exact shape against
the field's :class:`TensorField`; :func:`check_status` turns the library's status codes into
exceptions. Both raise :class:`AbiError` naming the struct and the field.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from typing import Any, ClassVar, Union

import torch
from torch import Tensor

_P = ctypes.c_void_p
_I64 = ctypes.c_int64
_INT = ctypes.c_int
_DBL = ctypes.c_double

# MrStatus (raster_abi.h)
STATUS_OK, STATUS_NO_MEMORY, STATUS_STRUCT_SIZE, STATUS_BAD_ARGUMENT = 0, 1, 2, 3

# mr_plan_count ids
COUNT_VISIBLE, COUNT_ENTRIES, COUNT_PAIRS = 0, 1, 2
# mr_plan_get ids
GET_VISIBLE, GET_MEANS2D, GET_CENTERS, GET_RAY_TRANSFORMS = 0, 1, 2, 3
GET_NORMALS, GET_RHO_CUT, GET_BBOXES, GET_ORDER = 4, 5, 6, 7


class AbiError(RuntimeError):
    """A struct or a tensor that breaks the library's ABI: a bug on the calling side, or a
    compiled library that does not match ``abi.py``."""


@dataclass(frozen=True)
class TensorField:
    """A pointer field of a struct and the tensor it must point to. ``shape`` holds ints and the
    size names "M" (surfels), "D" (channels), "H", "W" (pixels), filled in per call."""

    name: str
    dtype: torch.dtype
    shape: tuple[Union[int, str], ...]

    def shape_for(self, sizes: dict[str, int]) -> tuple[int, ...]:
        """The exact shape with the size names of one call filled in."""
        return tuple(sizes[s] if isinstance(s, str) else s for s in self.shape)

    def empty(self, sizes: dict[str, int]) -> Tensor:
        """An uninitialised CPU tensor this field accepts (for the library to write)."""
        return torch.empty(self.shape_for(sizes), dtype=self.dtype)


def checked_pointer(struct: str, field: TensorField, tensor: Tensor, sizes: dict[str, int]) -> int:
    """``tensor.data_ptr()`` once ``tensor`` is what ``field`` needs, else :class:`AbiError`."""
    shape = field.shape_for(sizes)
    problems = []
    if tensor.dtype != field.dtype:
        problems.append(f"dtype {tensor.dtype}")
    if tensor.device.type != "cpu":
        problems.append(f"device {tensor.device}")
    if tuple(tensor.shape) != shape:
        problems.append(f"shape {tuple(tensor.shape)}")
    if not tensor.is_contiguous():
        problems.append(f"strides {tensor.stride()} (not contiguous)")
    if problems:
        raise AbiError(f"cpu rasterizer: {struct}.{field.name} must be a contiguous CPU {field.dtype} "
                       f"tensor of shape {shape}; got {', '.join(problems)}")
    return tensor.data_ptr()


def _layout(scalars: tuple[tuple[str, Any], ...], tensors: tuple[TensorField, ...]) -> list:
    """``_fields_`` of a call struct: struct_size, the scalars, one pointer per tensor field."""
    return [("struct_size", _I64), *scalars, *((f.name, _P) for f in tensors)]


class CallStruct(ctypes.Structure):
    """Base of the call structs: ``TENSORS`` lists the pointer fields, in C order."""

    TENSORS: ClassVar[tuple[TensorField, ...]] = ()

    @classmethod
    def build(cls, sizes: dict[str, int], tensors: dict[str, Tensor], **scalars: Any) -> "CallStruct":
        """The struct with ``struct_size`` set, ``scalars`` as given and every pointer field from
        ``tensors`` (each checked by :func:`checked_pointer`; the names must match exactly)."""
        wanted = {f.name for f in cls.TENSORS}
        if set(tensors) != wanted:
            raise AbiError(f"cpu rasterizer: {cls.__name__} takes tensors {sorted(wanted)}, "
                           f"got {sorted(tensors)}")
        struct = cls(struct_size=ctypes.sizeof(cls), **scalars)
        for field in cls.TENSORS:
            setattr(struct, field.name, checked_pointer(cls.__name__, field, tensors[field.name], sizes))
        return struct


_F32, _F64 = torch.float32, torch.float64
_IMAGES = (("features", "D"), ("alpha", 1), ("normal", 3), ("depth", 1), ("median", 1), ("distortion", 1))
_INPUTS = (("means", ("M", 3)), ("quats", ("M", 4)), ("scales", ("M", 2)), ("opacities", ("M",)),
           ("features", ("M", "D")), ("background", ("D",)))


class PlanInputs(CallStruct):
    """MrPlanInputs: one rasterisation's inputs (``mr_plan_create``)."""

    TENSORS = (TensorField("K", _F64, (3, 3)), *(TensorField(n, _F32, s) for n, s in _INPUTS))
    _fields_ = _layout((("M", _I64), ("D", _I64), ("width", _I64), ("height", _I64),
                        ("near_plane", _DBL), ("far_plane", _DBL), ("nthreads", _I64)), TENSORS)


class ForwardOutputs(CallStruct):
    """MrForwardOutputs: the images ``mr_plan_forward`` writes."""

    TENSORS = tuple(TensorField(n, _F32, ("H", "W", c)) for n, c in _IMAGES)
    _fields_ = _layout((), TENSORS)


class BackwardGrads(CallStruct):
    """MrBackwardGrads: the images' gradients in (``g_*``), the inputs' gradients out (``d_*``)."""

    TENSORS = (*(TensorField(f"g_{n}", _F32, ("H", "W", c)) for n, c in _IMAGES),
               *(TensorField(f"d_{n}", _F32, s) for n, s in (*_INPUTS, ("means2d", ("M", 2)))))
    _fields_ = _layout((), TENSORS)


def check_status(call: str, status: int, context: str) -> None:
    """Raise for a non-zero status of ``call``: MemoryError when memory ran out (``context`` says
    where), :class:`AbiError` for a struct size or an argument the library refused."""
    if status == STATUS_OK:
        return
    if status == STATUS_NO_MEMORY:
        raise MemoryError(f"cpu rasterizer: out of memory {context}")
    if status == STATUS_STRUCT_SIZE:
        raise AbiError(f"cpu rasterizer: {call} refused the struct_size of its argument: abi.py and "
                       "raster_abi.h disagree on the layout (rebuild the library from these sources)")
    raise AbiError(f"cpu rasterizer: {call} refused an argument (status {status}) {context}")


SIGNATURES: dict[str, tuple[object, list[object]]] = {
    # inputs, out handle -> status (structs go by ctypes.byref; ctypes checks their type)
    "mr_plan_create": (_INT, [ctypes.POINTER(PlanInputs), ctypes.POINTER(_P)]),
    "mr_plan_free": (None, [_P]),
    "mr_plan_count": (_I64, [_P, _INT]),
    # handle, array id, out, out's size in bytes -> status
    "mr_plan_get": (_INT, [_P, _INT, _P, _I64]),
    "mr_plan_forward": (_INT, [_P, ctypes.POINTER(ForwardOutputs)]),
    "mr_plan_backward": (_INT, [_P, ctypes.POINTER(BackwardGrads)]),
    # frees the recycled plans kept for the next call
    "mr_pool_clear": (None, []),
}


def declare(lib: ctypes.CDLL) -> None:
    """Set argtypes/restype of every function (raises AttributeError when one is missing)."""
    for name, (restype, argtypes) in SIGNATURES.items():
        function = getattr(lib, name)
        function.restype = restype
        function.argtypes = argtypes
