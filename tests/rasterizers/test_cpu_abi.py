"""The cpu backend's C ABI (abi.py <-> raster_abi.h): checked tensors, checked struct sizes."""

from __future__ import annotations

import ctypes
from dataclasses import replace

import pytest
import torch

from moomins.rasterizers.cpu import abi, cpu_available
from moomins.rasterizers.cpu.build import load_library
from moomins.rasterizers.cpu.function import create_plan
from tests.rasterizers import scenes

pytestmark = pytest.mark.skipif(not cpu_available(), reason="the cpu rasterizer does not build here")

M, D = 5, 2
SIZES = {"M": M, "D": D}


def _plan_tensors() -> dict[str, torch.Tensor]:
    f32 = torch.float32
    return {"K": torch.eye(3, dtype=torch.float64), "means": torch.zeros(M, 3, dtype=f32),
            "quats": torch.zeros(M, 4, dtype=f32), "scales": torch.zeros(M, 2, dtype=f32),
            "opacities": torch.zeros(M, dtype=f32), "features": torch.zeros(M, D, dtype=f32),
            "background": torch.zeros(D, dtype=f32)}


def _build(tensors: dict[str, torch.Tensor]) -> abi.PlanInputs:
    return abi.PlanInputs.build(SIZES, tensors, M=M, D=D, width=8, height=6, near_plane=0.1,
                                far_plane=10.0, nthreads=1)


def test_a_correct_struct_carries_every_pointer() -> None:
    tensors = _plan_tensors()
    struct = _build(tensors)
    assert struct.struct_size == ctypes.sizeof(abi.PlanInputs)
    for name, tensor in tensors.items():
        assert getattr(struct, name) == tensor.data_ptr(), name
    assert (struct.M, struct.D, struct.width, struct.nthreads) == (M, D, 8, 1)


@pytest.mark.parametrize("name, bad, problem", [
    ("scales", torch.zeros(M, 3), "shape (5, 3)"),
    ("opacities", torch.zeros(M, dtype=torch.float64), "dtype torch.float64"),
    ("means", torch.zeros(3, M).T, "not contiguous"),
    ("K", torch.eye(3), "dtype torch.float32"),
    ("features", torch.zeros(M, D + 1), "shape (5, 3)"),
    ("background", torch.zeros(D, dtype=torch.int32), "dtype torch.int32"),
])
def test_a_wrong_tensor_is_refused_naming_its_field(name: str, bad: torch.Tensor, problem: str) -> None:
    tensors = _plan_tensors()
    tensors[name] = bad
    with pytest.raises(abi.AbiError, match=f"PlanInputs.{name} must be") as info:
        _build(tensors)
    assert problem in str(info.value)


def test_a_missing_or_unknown_tensor_is_refused() -> None:
    tensors = _plan_tensors()
    del tensors["background"]
    with pytest.raises(abi.AbiError, match="background"):
        _build(tensors)
    with pytest.raises(abi.AbiError, match="colours"):
        _build({**_plan_tensors(), "colours": torch.zeros(M, 3)})


def test_a_struct_size_mismatch_is_detected_by_the_library() -> None:
    lib = load_library().lib
    struct = _build(_plan_tensors())
    struct.struct_size -= 8  # a Python layout the library was not built with
    handle = ctypes.c_void_p()
    status = lib.mr_plan_create(ctypes.byref(struct), ctypes.byref(handle))
    assert status == abi.STATUS_STRUCT_SIZE and handle.value is None
    with pytest.raises(abi.AbiError, match="struct_size"):
        abi.check_status("mr_plan_create", status, "")
    scene = scenes.overlapping(0).to(torch.float32)
    plan = create_plan(replace(scene, background=torch.zeros(scene.features.shape[1])))
    outputs = {f.name: f.empty(plan.sizes) for f in abi.ForwardOutputs.TENSORS}
    forward = abi.ForwardOutputs.build(plan.sizes, outputs)
    forward.struct_size += 8
    assert lib.mr_plan_forward(plan.handle, ctypes.byref(forward)) == abi.STATUS_STRUCT_SIZE
    assert lib.mr_plan_backward(plan.handle, ctypes.byref(abi.BackwardGrads())) == abi.STATUS_STRUCT_SIZE


def test_reading_a_plan_array_checks_its_size_and_id() -> None:
    scene = scenes.overlapping(0).to(torch.float32)
    plan = create_plan(replace(scene, background=torch.zeros(scene.features.shape[1])))
    n = scene.n_surfels
    assert plan.get(abi.GET_CENTERS, (n, 2), torch.float32).shape == (n, 2)
    with pytest.raises(abi.AbiError, match="mr_plan_get"):
        plan.get(abi.GET_CENTERS, (n, 3), torch.float32)
    with pytest.raises(abi.AbiError, match="mr_plan_get"):
        plan.get(99, (n,), torch.float32)


def test_the_struct_types_are_checked_by_ctypes() -> None:
    lib = load_library().lib
    with pytest.raises(ctypes.ArgumentError):
        lib.mr_plan_forward(None, ctypes.byref(abi.BackwardGrads()))
