"""The ``cpu`` backend: the compiled library behind a ``torch.autograd.Function``.

The library is called through the structs of ``abi.py`` (every tensor checked before its pointer
goes in); a :class:`Plan` holds the library's state of one call between forward and backward.

Everything per surfel and per pixel runs in C++ (``raster_*.cpp``): the projection of
``projection.py`` (ray transforms, camera-facing normals, centres, exact footprint boxes,
visibility, depth order), binning into 16x16 tiles, compositing and the backward pass of both.
The torch projection would cost more than the whole compositing pass at 80k surfels, so it is
re-implemented there (tests check the two agree). Computation is float32; float64 inputs are
converted and outputs keep the inputs' dtype.

``means2d`` is a leaf holding the NDC centres; it is an input of the Function (its value is not
used: it stands for a zero-valued shift of the centres, as in ``projection.py``) whose gradient
the library returns, so ``means2d.grad`` is the densification signal.
"""

from __future__ import annotations

import ctypes
import weakref
from dataclasses import replace
from typing import Any, Optional

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

import moomins.rasterizers.cpu.abi as abi
from moomins.errors import ConfigError
from moomins.rasterizers.base import RasterInputs, RasterMeta, RasterOutput, check_inputs, functional
from moomins.rasterizers.cpu.build import load_library
from moomins.registry import RASTERIZERS

_F32 = torch.float32


class Plan:
    """One call's C++ state (projection, bins, per-pixel state for backward); freed with the
    object (the autograd graph keeps it alive until backward has run or the graph is dropped)."""

    def __init__(self, lib: Any, handle: int, M: int, D: int, width: int, height: int) -> None:
        self.lib, self.handle = lib, handle
        self.M, self.D, self.width, self.height = M, D, width, height
        self._free = weakref.finalize(self, lib.mr_plan_free, handle)

    def get(self, what: int, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        """A copy of the plan's array ``what`` (``abi.GET_*``); the library checks its size."""
        out = torch.empty(shape, dtype=dtype)
        status = self.lib.mr_plan_get(self.handle, what, out.data_ptr(), out.numel() * out.element_size())
        abi.check_status("mr_plan_get", status, f"(array {what} read as {dtype} of shape {shape})")
        return out

    def count(self, what: int) -> int:
        return int(self.lib.mr_plan_count(self.handle, what))

    @property
    def sizes(self) -> dict[str, int]:
        """The size names of ``abi.TensorField`` shapes for this call."""
        return {"M": self.M, "D": self.D, "H": self.height, "W": self.width}


def create_plan(inputs: RasterInputs) -> Plan:
    """Projection, order and bins of one call (no autograd; values only); ``inputs.background``
    must be a tensor (the backend passes zeros for None)."""
    lib = load_library().lib
    tensors = {name: getattr(inputs, name).detach().to(_F32).contiguous()
               for name in ("means", "quats", "scales", "opacities", "features", "background")}
    tensors["K"] = inputs.K.detach().to(torch.float64).contiguous()
    M, D = inputs.n_surfels, inputs.features.shape[1]
    width, height = int(inputs.width), int(inputs.height)
    struct = abi.PlanInputs.build(
        {"M": M, "D": D}, tensors, M=M, D=D, width=width, height=height, near_plane=float(inputs.near),
        far_plane=float(inputs.far), nthreads=max(1, torch.get_num_threads()),
    )
    handle = ctypes.c_void_p()
    status = lib.mr_plan_create(ctypes.byref(struct), ctypes.byref(handle))
    abi.check_status("mr_plan_create", status, f"for {M} surfels at {width}x{height}")
    return Plan(lib, handle.value, M, D, width, height)


def release_cached_memory() -> None:
    """Free the buffers the library keeps for the next call (a couple of recycled plans, about
    50 MB per 80k surfels); the next call allocates afresh."""
    load_library().lib.mr_pool_clear()


class CompositeFunction(torch.autograd.Function):
    """features, alpha, normal, depth, median depth, distortion of a :class:`Plan`, with the
    gradients w.r.t. means, quats, scales, opacities, features, background and means2d."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        means: Tensor,
        quats: Tensor,
        scales: Tensor,
        opacities: Tensor,
        features: Tensor,
        background: Tensor,
        means2d: Tensor,
        plan: Plan,
    ) -> tuple[Tensor, ...]:
        outputs = {field.name: field.empty(plan.sizes) for field in abi.ForwardOutputs.TENSORS}
        struct = abi.ForwardOutputs.build(plan.sizes, outputs)
        abi.check_status("mr_plan_forward", plan.lib.mr_plan_forward(plan.handle, ctypes.byref(struct)),
                         "in the forward pass")
        ctx.plan = plan
        ctx.dtypes = [t.dtype for t in (means, quats, scales, opacities, features, background, means2d)]
        return tuple(outputs.values())

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, *grads: Tensor) -> tuple[Optional[Tensor], ...]:  # type: ignore[override]
        plan: Plan = ctx.plan
        # The images' gradients (g_*, one per output) in; the inputs' (d_*) out, every row written
        # by the library (zeros for surfels that are not visible).
        image_fields = abi.BackwardGrads.TENSORS[:len(grads)]
        input_fields = abi.BackwardGrads.TENSORS[len(grads):]
        g_in = [field.empty(plan.sizes) for field in input_fields]
        tensors = {field.name: grad.to(_F32).contiguous() for field, grad in zip(image_fields, grads)}
        tensors.update((field.name, grad) for field, grad in zip(input_fields, g_in))
        struct = abi.BackwardGrads.build(plan.sizes, tensors)
        abi.check_status("mr_plan_backward", plan.lib.mr_plan_backward(plan.handle, ctypes.byref(struct)),
                         "in the backward pass")
        return (*(g.to(dtype) for g, dtype in zip(g_in, ctx.dtypes)), None)


@RASTERIZERS.register("cpu")
@functional
def rasterize_cpu(inputs: RasterInputs) -> RasterOutput:
    """The ``cpu`` backend: the contract of ``moomins/rasterizers/base.py``, compiled.

    Raises :class:`~moomins.errors.BackendUnavailableError` when the library cannot be built here.
    """
    check_inputs(inputs)
    means, features = inputs.means, inputs.features
    if means.device.type != "cpu":
        raise ConfigError(f"rasterizer 'cpu' needs CPU tensors, got {means.device}; use 'gsplat' or 'torch'")
    if inputs.background is None:
        inputs = replace(inputs, background=features.new_zeros(features.shape[1]))
    plan = create_plan(inputs)
    M = inputs.n_surfels
    means2d = plan.get(abi.GET_MEANS2D, (M, 2), _F32).to(means.dtype).requires_grad_(True)
    visible = plan.get(abi.GET_VISIBLE, (M,), torch.uint8).bool()
    centers = plan.get(abi.GET_CENTERS, (M, 2), _F32).to(means.dtype)
    outputs = CompositeFunction.apply(means, inputs.quats, inputs.scales, inputs.opacities, features,
                                      inputs.background, means2d, plan)
    feats, alpha, normal, depth, median, distortion = (t.to(means.dtype) for t in outputs)
    return RasterOutput(
        features=feats,
        alpha=alpha,
        normal=normal,
        depth=depth,
        median_depth=median,
        distortion=distortion,
        means2d=means2d,
        visible=visible,
        meta=RasterMeta(centers=centers, depths=means[:, 2].detach(), n_pairs=plan.count(abi.COUNT_PAIRS),
                        backend="cpu"),
    )
