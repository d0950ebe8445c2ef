"""The rasterizer contract every backend ("torch", "cpu", "gsplat", plug-ins) implements.

A backend is a plain function (gsplat's style, no classes to learn)::

    out = rasterize(means, quats, scales, opacities, features, K, width, height,
                    background=None, near=0.01, far=1e10)

Inputs (all on one device; float32 or float64):
    means (M,3)      surfel centres in the CAMERA frame (OpenCV: x right, y down, z forward).
    quats (M,4)      rotations, wxyz, need not be normalised. The first two columns of R(q)
                     are the tangent axes t_u, t_v; the third is the (unoriented) normal.
    scales (M,2)     linear extents s_u, s_v along t_u, t_v (not log-scales).
    opacities (M,)   in [0, 1].
    features (M,D)   any per-surfel channels, D >= 1 (colour, albedo, roughness, ids...).
    K (3,3)          OpenCV/BOP intrinsics: the centre of pixel (u, v) is at exactly (u, v).
    width, height    image size in pixels.
    background       (D,) or None (zeros): composited behind the surfels as T_final * background.
    near, far        scene-unit clipping distances; also the NDC mapping of the distortion.

Definitions (2DGS, Huang et al. 2024; ``REFERENCES.md``):
    Ray transform. M_i = K [s_u t_u, s_v t_v, p] maps splat coordinates (u, v, 1) to homogeneous
    pixels; its rows are T_u, T_v, T_w. For the pixel centre (x, y) the homogeneous planes are
    h_u = x T_w - T_u and h_v = y T_w - T_v, their intersection q = h_u x h_v and
    (u, v) = (q_x / q_z, q_y / q_z).
    Footprint. rho_3d = u^2 + v^2 and rho_2d = 2 |(x, y) - c|^2 (c the projected centre, the
    low-pass filter of 2DGS); rho = min(rho_3d, rho_2d), G = exp(-rho / 2), alpha = min(0.99, o G).
    A pair whose ray is (nearly) parallel to the splat plane, q_x^2 + q_y^2 >= 1e4 q_z^2, has
    rho_3d = +inf (its 3D Gaussian value is below exp(-5000) anyway) so it cannot make NaNs.
    Intersection depth. z = u T_w.x + v T_w.y + T_w.z where rho_3d <= rho_2d, else the centre
    depth T_w.z (as 2DGS does when the low-pass filter wins).
    A pair contributes iff alpha >= 1/255 and z >= near. A surfel takes part at all iff its centre
    depth lies in (near, far), o > 1/255 and its footprint box (every pixel centre where alpha can
    reach 1/255, see ``projection.footprint_boxes``) meets the image: that is ``visible``, 3DGS's
    "radius > 0" (an occluded surfel is visible; its gradient is simply zero).
    Order. Surfels are composited front to back in ascending CENTRE depth (ties: lower index
    first), the same order for every pixel, as every tile rasterizer sorts.
    Stop. Running transmittance T starts at 1; a contributing pair with T (1 - alpha) < 1e-4 ends
    the pixel: neither it nor anything behind it is added (the 3DGS/2DGS rule). Otherwise its
    weight is w = alpha T and T <- T (1 - alpha).
    Normal. n_i = t_u x t_v, flipped so that n_i . p_i <= 0 (facing the camera).

Outputs (:class:`RasterOutput`):
    features (H,W,D)  sum_k w_k f_k + T_final * background.
    alpha (H,W,1)     sum_k w_k (= 1 - T_final), the accumulated opacity.
    normal (H,W,3)    sum_k w_k n_k, NOT normalised (as 2DGS renders it; divide by alpha for a
                      unit normal).
    depth (H,W,1)     expected intersection depth, ALPHA-NORMALISED: sum_k w_k z_k / alpha where
                      alpha > 0, else 0.
    median_depth (H,W,1)  z of the last contributing pair whose incoming T is > 0.5 (2DGS's
                      median); 0 where nothing contributes. Its gradient flows to that pair only.
    distortion (H,W,1) sum_k sum_{l<k} w_k w_l (m_k - m_l)^2 with the NDC depth
                      m = far / (far - near) (1 - near / z) of each pair's intersection depth
                      (2DGS's one-pass form; half of the symmetric double sum).
    means2d (M,2)     the projected centres in NDC, x_ndc = (2 c_x + 1) / W - 1 (y likewise with H).
                      Its ``.grad`` after backward is the densification signal of 3DGS/2DGS: the
                      gradient of the loss w.r.t. the projected centre, moved by translating the
                      surfel parallel to the image plane, in NDC units (pixel gradient x W/2,
                      x H/2), so that tau = 0.0002 means what it means there.
    visible (M,)      bool, the surfel took part (radius > 0 in 3DGS terms).
    meta              :class:`RasterMeta`: ``centers`` (M,2) pixels, ``depths`` (M,) centre depths
                      (both detached), ``n_pairs`` (int) pixel-surfel pairs evaluated, ``backend``
                      (str), and ``extras``, backend-specific diagnostics outside the contract.

Every output is differentiable w.r.t. means, quats, scales, opacities, features and background.

Forms. :class:`RasterInputs` is the same call as one value (``inputs.render(rasterize)``). A
backend is written on it (``render(inputs, *, options...)``) and :func:`functional` gives it the
functional signature above, so the argument list is spelled out once (:class:`Rasterizer`);
:func:`check_inputs` validates it. :func:`get_rasterizer` and :func:`resolve_name` look names up
in ``moomins.registry.RASTERIZERS``, which resolves the alias "auto" (``auto.py``).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable, Optional, Protocol

import torch
from torch import Tensor

from moomins.errors import ConfigError
from moomins.registry import RASTERIZERS

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_STOP = 1e-4
LOWPASS_INV_SQUARE = 2.0  # rho_2d = 2 |d|^2, 2DGS's FilterInvSquare
PARALLEL_RATIO = 1e4  # q_x^2 + q_y^2 >= PARALLEL_RATIO q_z^2: the ray grazes the splat plane
MEDIAN_T = 0.5
DEFAULT_NEAR = 0.01
DEFAULT_FAR = 1e10


@dataclass(frozen=True)
class RasterMeta:
    """What a backend reports beside the images (the ``meta`` of gsplat's ``rasterization_2dgs``)."""

    centers: Tensor  # (M,2) projected centres in pixels (OpenCV centres), detached
    depths: Tensor  # (M,) centre depths, detached
    n_pairs: int  # pixel-surfel pairs the backend evaluated
    backend: str  # the registered name of the backend that rendered
    extras: dict[str, Any] = field(default_factory=dict)  # backend-specific, not part of the contract


@dataclass
class RasterOutput:
    """Per-pixel and per-surfel results of one rasterisation (see the module docstring)."""

    features: Tensor
    alpha: Tensor
    normal: Tensor
    depth: Tensor
    median_depth: Tensor
    distortion: Tensor
    means2d: Tensor
    visible: Tensor
    meta: RasterMeta


class Rasterizer(Protocol):
    """The call signature of a backend: the one place the contract's argument list is written."""

    def __call__(
        self,
        means: Tensor,
        quats: Tensor,
        scales: Tensor,
        opacities: Tensor,
        features: Tensor,
        K: Tensor,
        width: int,
        height: int,
        background: Optional[Tensor] = None,
        near: float = DEFAULT_NEAR,
        far: float = DEFAULT_FAR,
    ) -> RasterOutput: ...


@dataclass(frozen=True)
class RasterInputs:
    """The arguments of one functional ``rasterize(...)`` call as one value (see the module
    docstring for shapes and units). Backends, the model, tests and benchmarks share it; the
    functional call stays the contract and this is an additional form of it."""

    means: Tensor  # (M,3) camera frame
    quats: Tensor  # (M,4) wxyz
    scales: Tensor  # (M,2) linear
    opacities: Tensor  # (M,) in [0, 1]
    features: Tensor  # (M,D)
    K: Tensor  # (3,3) OpenCV
    width: int
    height: int
    background: Optional[Tensor] = None  # (D,) or None
    near: float = DEFAULT_NEAR
    far: float = DEFAULT_FAR

    def args(self) -> tuple:
        """The positional arguments of ``rasterize(...)`` in contract order."""
        return (self.means, self.quats, self.scales, self.opacities, self.features, self.K,
                self.width, self.height)

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``rasterize(...)``."""
        return {"background": self.background, "near": self.near, "far": self.far}

    def render(self, rasterize: "Rasterizer") -> RasterOutput:
        """``rasterize(*self.args(), **self.kwargs())``."""
        return rasterize(*self.args(), **self.kwargs())

    @property
    def n_surfels(self) -> int:
        """M, the number of surfels."""
        return int(self.means.shape[0])

    def to(self, dtype: Optional[torch.dtype] = None,
           device: Optional[torch.device | str] = None) -> "RasterInputs":
        """The same inputs with every tensor (K and the background included) cast to ``dtype``
        and/or moved to ``device``; None keeps what each tensor has."""
        moved = {f.name: getattr(self, f.name).to(device=device, dtype=dtype)
                 for f in fields(self) if isinstance(getattr(self, f.name), Tensor)}
        return replace(self, **moved)


_CONTRACT = tuple(inspect.signature(Rasterizer.__call__).parameters.values())[1:]  # without self


def functional(render: Callable[..., RasterOutput]) -> Rasterizer:
    """The functional form of a backend written as ``render(inputs, *, options...)``.

    The result takes the contract's arguments (:class:`Rasterizer`, positional or by keyword) and
    ``render``'s keyword-only options, packs the former into one :class:`RasterInputs` and calls
    ``render``; its ``inspect.signature``, name and docstring are the full call's and ``render``'s.
    """
    options = [p for p in inspect.signature(render).parameters.values() if p.kind is p.KEYWORD_ONLY]
    signature = inspect.Signature([*_CONTRACT, *options], return_annotation=RasterOutput)

    def rasterize(*args: Any, **kwargs: Any) -> RasterOutput:
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        values = bound.arguments
        inputs = RasterInputs(**{p.name: values[p.name] for p in _CONTRACT})
        return render(inputs, **{p.name: values[p.name] for p in options})

    rasterize.__signature__ = signature  # type: ignore[attr-defined]
    for attribute in ("__module__", "__name__", "__qualname__", "__doc__"):
        setattr(rasterize, attribute, getattr(render, attribute))
    return rasterize  # type: ignore[return-value]


def check_inputs(inputs: RasterInputs) -> None:
    """Raise :class:`ConfigError` naming the argument whose shape or value breaks the contract."""
    means, features, background = inputs.means, inputs.features, inputs.background
    m = means.shape[0] if means.dim() == 2 else -1
    expected = {
        "means": (means, (m, 3)),
        "quats": (inputs.quats, (m, 4)),
        "scales": (inputs.scales, (m, 2)),
        "opacities": (inputs.opacities, (m,)),
        "K": (inputs.K, (3, 3)),
    }
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape:
            raise ConfigError(f"rasterizer: {name} must have shape {shape}, got {tuple(tensor.shape)}")
    if features.dim() != 2 or features.shape[0] != m or features.shape[1] < 1:
        raise ConfigError(f"rasterizer: features must have shape ({m}, D>=1), got {tuple(features.shape)}")
    if background is not None and tuple(background.shape) != (features.shape[1],):
        raise ConfigError(
            f"rasterizer: background must have shape ({features.shape[1]},), got {tuple(background.shape)}"
        )
    devices = {t.device for t in (means, inputs.quats, inputs.scales, inputs.opacities, features, inputs.K)}
    if len(devices) != 1:
        raise ConfigError(f"rasterizer: all inputs must be on one device, got {sorted(map(str, devices))}")
    width, height, near, far = inputs.width, inputs.height, inputs.near, inputs.far
    if int(width) <= 0 or int(height) <= 0:
        raise ConfigError(f"rasterizer: image size must be positive, got {width}x{height}")
    if not (0.0 < near < far):
        raise ConfigError(f"rasterizer: need 0 < near < far, got near={near}, far={far}")


def ndc_from_pixels(centers: Tensor, width: int, height: int) -> Tensor:
    """Pixel coordinates (OpenCV centres) → NDC, the inverse of 3DGS's ``ndc2Pix``."""
    size = centers.new_tensor([float(width), float(height)])
    return (2.0 * centers + 1.0) / size - 1.0


def resolve_name(name: str) -> str:
    """The concrete backend a rasterizer name stands for: "auto" becomes the fastest backend that
    runs here (``auto.choose_backend``, chosen once and logged), any other name is itself. The
    registry's :meth:`~moomins.registry.Registry.resolve` is the one place that resolves it."""
    return RASTERIZERS.resolve(name)


def get_rasterizer(name: str) -> Rasterizer:
    """The backend registered as ``name`` ("torch", "cpu", "gsplat" or "auto").

    "auto" picks the fastest backend that can run here: gsplat where CUDA and gsplat are present,
    else the compiled cpu backend where it builds, else torch. Unknown names raise
    :class:`~moomins.errors.UnknownNameError` listing the known ones.
    """
    return RASTERIZERS.get(name)
