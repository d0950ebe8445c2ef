"""The ``cpu`` backend: the compiled library behind a ``torch.autograd.Function``.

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

import weakref
from typing import Any, Optional

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from moomins.errors import ConfigError
from moomins.rasterizers.base import RasterOutput, check_inputs
from moomins.rasterizers.cpu import abi
from moomins.rasterizers.cpu.build import load_library


class Plan:
    """One call's C++ state (projection, bins, per-pixel state for backward); freed with the
    object (the autograd graph keeps it alive until backward has run or the graph is dropped)."""

    def __init__(self, lib: Any, handle: int, M: int, D: int, width: int, height: int) -> None:
        self.lib, self.handle = lib, handle
        self.M, self.D, self.width, self.height = M, D, width, height
        self._free = weakref.finalize(self, lib.mr_plan_free, handle)

    def get(self, what: int, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        out = torch.empty(shape, dtype=dtype)
        if self.lib.mr_plan_get(self.handle, what, out.data_ptr()) != 0:
            raise RuntimeError(f"cpu rasterizer: unknown plan array {what}")
        return out

    def count(self, what: int) -> int:
        return int(self.lib.mr_plan_count(self.handle, what))


def create_plan(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    K: Tensor,
    width: int,
    height: int,
    background: Tensor,
    near: float,
    far: float,
) -> Plan:
    """Projection, order and bins of one call (no autograd; values only)."""
    lib = load_library().lib
    f32 = torch.float32
    inputs = [t.detach().to(f32).contiguous() for t in (means, quats, scales, opacities, features, background)]
    K64 = K.detach().to(torch.float64).contiguous()
    M, D = means.shape[0], features.shape[1]
    threads = max(1, torch.get_num_threads())
    handle = lib.mr_plan_create(
        M, D, width, height, float(near), float(far), K64.data_ptr(), *(t.data_ptr() for t in inputs), threads
    )
    if not handle:
        raise MemoryError(f"cpu rasterizer: out of memory for {M} surfels at {width}x{height}")
    return Plan(lib, handle, M, D, width, height)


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
        H, W, D = plan.height, plan.width, plan.D
        f32 = torch.float32
        outputs = (
            torch.empty(H, W, D, dtype=f32),
            torch.empty(H, W, 1, dtype=f32),
            torch.empty(H, W, 3, dtype=f32),
            torch.empty(H, W, 1, dtype=f32),
            torch.empty(H, W, 1, dtype=f32),
            torch.empty(H, W, 1, dtype=f32),
        )
        if plan.lib.mr_plan_forward(plan.handle, *(t.data_ptr() for t in outputs)) != 0:
            raise MemoryError("cpu rasterizer: out of memory in the forward pass")
        ctx.plan = plan
        ctx.dtypes = [t.dtype for t in (means, quats, scales, opacities, features, background, means2d)]
        return outputs

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, *grads: Tensor) -> tuple[Optional[Tensor], ...]:  # type: ignore[override]
        plan: Plan = ctx.plan
        M, D = plan.M, plan.D
        f32 = torch.float32
        g_out = [g.to(f32).contiguous() for g in grads]
        # Every row is written by the library (zeros for surfels that are not visible).
        g_in = (
            torch.empty(M, 3, dtype=f32),
            torch.empty(M, 4, dtype=f32),
            torch.empty(M, 2, dtype=f32),
            torch.empty(M, dtype=f32),
            torch.empty(M, D, dtype=f32),
            torch.empty(D, dtype=f32),
            torch.empty(M, 2, dtype=f32),
        )
        status = plan.lib.mr_plan_backward(plan.handle, *(t.data_ptr() for t in g_out), *(t.data_ptr() for t in g_in))
        if status != 0:
            raise MemoryError("cpu rasterizer: out of memory in the backward pass")
        return (*(g.to(dtype) for g, dtype in zip(g_in, ctx.dtypes)), None)


def rasterize_cpu(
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
    """The ``cpu`` backend: the contract of ``moomins/rasterizers/base.py``, compiled.

    Raises :class:`~moomins.errors.BackendUnavailableError` when the library cannot be built here.
    """
    check_inputs(means, quats, scales, opacities, features, K, width, height, background, near, far)
    if means.device.type != "cpu":
        raise ConfigError(f"rasterizer 'cpu' needs CPU tensors, got {means.device}; use 'gsplat' or 'torch'")
    width, height = int(width), int(height)
    if background is None:
        background = features.new_zeros(features.shape[1])
    plan = create_plan(means, quats, scales, opacities, features, K, width, height, background, near, far)
    M = means.shape[0]
    means2d = plan.get(abi.GET_MEANS2D, (M, 2), torch.float32).to(means.dtype).requires_grad_(True)
    visible = plan.get(abi.GET_VISIBLE, (M,), torch.uint8).bool()
    centers = plan.get(abi.GET_CENTERS, (M, 2), torch.float32).to(means.dtype)
    outputs = CompositeFunction.apply(means, quats, scales, opacities, features, background, means2d, plan)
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
        meta={
            "centers": centers,
            "depths": means[:, 2].detach(),
            "n_pairs": plan.count(abi.COUNT_PAIRS),
            "backend": "cpu",
        },
    )
