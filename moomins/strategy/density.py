"""Adaptive density control (ADC) of the canonical surfels, multi-instance (MooMIns Eq. tau_new).

3DGS/2DGS clone or split a Gaussian whose mean view-space positional gradient exceeds tau
(the paper's Eq. tresh): sum_t vis(G_i,t) |grad p2D_i| / sum_t vis(G_i,t) > tau. Their code
assumes each Gaussian is seen at most once per step. In MooMIns every canonical surfel i is
rendered once per kept instance j, so the paper counts every visible copy (Eq. tau_new):

    sum_t sum_j vis(G_ij,t) |grad p2D_ij| / sum_t sum_j vis(G_ij,t) > tau.

``mode="multi_instance"`` implements Eq. tau_new: after each backward, every visible composed
surfel (i, j) adds the norm of ITS OWN NDC positional gradient to canonical surfel i's sum and 1
to its count (a surfel seen by three instances in one step counts three).

``mode="standard"`` is the single-view rule of Eq. tresh applied naively to the composed image,
the baseline the paper argues against: a canonical surfel is one Gaussian with one visibility per
step (visible if any of its copies is) and one view-space gradient, which — as for any parameter
shared by the copies — is the SUM of the copies' gradients; so the numerator adds
|sum_j grad p2D_ij| and the count adds at most 1. (It is what an unmodified 3DGS/2DGS/SV
densifier reports when one screen-space gradient holder per canonical Gaussian is shared by all
instances.) ``mode="off"`` disables density control.

Everything else is 2DGS's unchanged (REFERENCES.md), on this schedule for a 30k-step run and
scaled to the run by :mod:`moomins.schedule` (:func:`~moomins.schedule.scaled_density_steps`,
whose :meth:`~moomins.schedule.Schedule.events` say when to gather, densify and reset):
    * statistics are gathered while step < densify_until (15000);
    * every ``densify_every`` (100) steps once step > densify_from (500): clone where the largest
      scale <= 0.01 x extent, else split into 2; then prune opacity < 0.05 and, once the first
      opacity reset has passed, world size > 0.1 x extent and screen radius > 20 px; the
      statistics are then reset;
    * every ``reset_every`` (3000) steps (while step < densify_until): opacities clamped to <= 0.01
      and the opacity moments zeroed. (gsplat 1.5.3's DefaultStrategy writes
      ``step % reset_every == 0 & step > 0``, which Python parses as a chained comparison ending
      in ``0 > 0``, so its reset never fires; here it does, and ``DensityState.resets`` counts it.)

Scaling to shorter runs. Start, stop and reset interval scale with the run; the densification
interval too, but not below ``min_interval`` (10) steps, so that its statistics average enough
visibilities. What must NOT scale is the time an opacity reset needs to recover: the opacity
learning rate is per step (Adam moves a logit by about lr = 0.05 per step), and climbing from
0.01 back over the pruning threshold 0.05 takes ~35 steps. 3DGS leaves 100 (its first
densification after a reset comes ``densify_every`` = 100 steps later); a naive scaling to a
3000-step run would leave 10 and prune EVERY surfel. So after each reset densification pauses
for ``reset_pause`` (100) steps (gsplat's ``pause_refine_after_reset`` idea), and the reset
interval never drops below ``min_reset_every`` (200) steps.
``extent`` is the system's canonical radius, the one the position learning rate also uses.

Screen radius. The fixed camera sees only the poses change between steps, so the screen radius
of a surfel is computed at pruning time from the projection of ALL active instances (the largest
over its copies), with 2DGS's definition (half the larger side of the bounding box of the 3 sigma
splat ellipse, in pixels; :func:`screen_radii`). That needs no per-step radii from the backend and
judges surfels created by the same densification by their own size. (In the reference 3DGS
code, ``densification_postfix`` zeroes ``max_radii2D`` before the pruning reads it, so the
screen-size rule has no effect there; it is implemented here as the papers describe it.)

All parameter surgery goes through ``moomins.models.optim_ops`` (duplicate, split, remove,
reset_opacity), which keeps every surfel parameter, its parameter group and its Adam moments
aligned row by row. ``max_surfels`` caps growth so CPU runs stay bounded: when the candidates
exceed the budget, those with the largest mean gradient are densified.

As gsplat's ``DefaultStrategy``: :meth:`DensityStrategy.initialize_state` makes the explicit
:class:`DensityState` (checkpointed by the system) and :meth:`DensityStrategy.step_post_backward`
takes the surfels, the optimizer, the state, the step's events and the render's
:class:`RenderInfo`, which :func:`_check_info` checks before anything is read from it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Optional

import torch
from torch import Tensor

from moomins.configs.callbacks import DensityConfig
from moomins.errors import ConfigError
from moomins.geometry import quaternion_to_matrix
from moomins.models import optim_ops
from moomins.models.compose import ComposedScene
from moomins.models.surfels import CanonicalSurfels
from moomins.rasterizers import RasterOutput
from moomins.schedule import Events

log = logging.getLogger("moomins")

MODES = ("multi_instance", "standard", "off")


@dataclass
class RenderInfo:
    """What density control reads from one training render (gsplat's ``info``): the rasterizer's
    per-surfel outputs and which canonical surfel each composed surfel is."""

    means2d: Tensor  # (M,2) projected centres; ``.grad`` after backward: the NDC positional gradient
    visible: Tensor  # (M,) bool, radius > 0
    canonical_index: Tensor  # (M,) long
    n_canonical: int  # N of the canonical surfels the render used
    K: Tensor  # (3,3) the camera (screen radii at pruning time)
    width: int
    height: int

    @classmethod
    def of(cls, raster: RasterOutput, scene: ComposedScene, n_canonical: int, K: Tensor, width: int,
           height: int) -> "RenderInfo":
        """The info of a render of ``scene`` (composed from ``n_canonical`` surfels) that gave ``raster``."""
        return cls(raster.means2d, raster.visible, scene.canonical_index, int(n_canonical), K, int(width),
                   int(height))


def _check_info(info: RenderInfo, n: int) -> bool:
    """Assert the shapes density control relies on; False when there is no gradient to gather."""
    m = info.canonical_index.shape[0]
    assert info.n_canonical == n, f"the render used {info.n_canonical} canonical surfels, the model has {n}"
    assert tuple(info.means2d.shape) == (m, 2), f"means2d {tuple(info.means2d.shape)} for {m} composed surfels"
    assert tuple(info.visible.shape) == (m,), f"visible {tuple(info.visible.shape)} for {m} composed surfels"
    return info.means2d.grad is not None


@dataclass
class DensityState:
    """Explicit statistics, one row per canonical surfel (reset after every densification), and the
    generator of the split children."""

    grad_sum: Tensor  # (N,) sum of gradient norms (numerator of Eq. tau_new / tresh)
    count: Tensor  # (N,) number of visibilities (denominator)
    generator: torch.Generator
    resets: int = 0  # opacity resets done
    densifications: int = 0
    history: list = field(default_factory=list)  # one Densification per densification

    @staticmethod
    def zeros(n: int, device: torch.device | str = "cpu",
              generator: Optional[torch.Generator] = None) -> "DensityState":
        return DensityState(torch.zeros(n, device=device), torch.zeros(n, device=device),
                            generator if generator is not None else torch.Generator())

    def clear(self, n: int, device: Optional[torch.device | str] = None) -> None:
        """Zero statistics for ``n`` surfels (on ``device``, default the current one); counters and
        generator are kept."""
        device = self.grad_sum.device if device is None else device
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)

    def to_dict(self) -> dict:
        """Plain tensors and numbers (a checkpoint is loaded with ``weights_only=True``)."""
        return {"grad_sum": self.grad_sum.cpu(), "count": self.count.cpu(), "resets": self.resets,
                "densifications": self.densifications, "generator": self.generator.get_state()}

    @staticmethod
    def from_dict(values: dict) -> "DensityState":
        generator = torch.Generator()
        generator.set_state(values["generator"])
        return DensityState(values["grad_sum"], values["count"], generator, int(values["resets"]),
                            int(values["densifications"]))


@dataclass
class Densification:
    """What one densification did."""

    cloned: int
    split: int
    pruned: int
    surfels: int  # N afterwards


@dataclass
class DensityChange:
    """What density control did after one step (nothing when both are empty)."""

    densification: Optional[Densification] = None
    opacity_reset: bool = False

    def scalars(self) -> dict[str, float]:
        """``adc/<name>`` values of what happened, for the run's logger."""
        values = {} if self.densification is None else {f"adc/{k}": float(v) for k, v in
                                                         vars(self.densification).items()}
        if self.opacity_reset:
            values["adc/opacity_reset"] = 1.0
        return values


def accumulate(state: DensityState, grad: Tensor, visible: Tensor, canonical_index: Tensor, mode: str) -> None:
    """Add one step's statistics: ``grad`` (M,2) NDC gradients of the composed surfels,
    ``visible`` (M,) bool, ``canonical_index`` (M,) long (see the module docstring for modes)."""
    n = state.grad_sum.shape[0]
    grad = grad.detach().to(state.grad_sum.device, torch.float32)
    visible = visible.to(state.grad_sum.device).bool()
    index = canonical_index.to(state.grad_sum.device).long()
    if mode == "multi_instance":
        # Eq. tau_new: every visible copy (i, j) counts, with its own gradient norm.
        vis = visible.float()
        state.grad_sum.index_add_(0, index, grad.norm(dim=-1) * vis)
        state.count.index_add_(0, index, vis)
    elif mode == "standard":
        # Eq. tresh on the composed image: one Gaussian, one (summed) gradient, one visibility.
        summed = torch.zeros(n, 2, device=grad.device).index_add_(0, index, grad * visible[:, None].float())
        seen = torch.zeros(n, device=grad.device).index_add_(0, index, visible.float()) > 0
        state.grad_sum += summed.norm(dim=-1) * seen.float()
        state.count += seen.float()
    else:
        raise ValueError(f"adc.mode must be one of {MODES}, got {mode!r}")


def mean_gradient(state: DensityState) -> Tensor:
    """(N,) sum / count; 0 where never visible."""
    return torch.where(state.count > 0, state.grad_sum / state.count.clamp_min(1.0), torch.zeros_like(state.grad_sum))


def screen_radii(means: Tensor, quats: Tensor, scales: Tensor, K: Tensor, cutoff: float = 3.0) -> Tensor:
    """(M,) screen radius in pixels of camera-frame surfels, 2DGS's definition.

    The splat ellipse u^2 + v^2 <= cutoff^2 maps to the image by M = K [s_u t_u, s_v t_v, p]; its
    dual conic is Q = M diag(c^2, c^2, -1) M^T and the tangent lines x = const give the half
    widths sqrt(Q02^2 - Q00 Q22) / |Q22| (likewise y). The radius is the larger of the two,
    at least the low-pass filter's cutoff x 0.707 px. An ellipse reaching behind the camera
    (Q22 >= 0) has no bounded image and gets radius 0, as 2DGS culls it.
    """
    rot = quaternion_to_matrix(quats)
    K = K.to(means.dtype)
    cols = torch.stack([scales[:, :1] * rot[..., 0], scales[:, 1:2] * rot[..., 1], means], dim=-1)  # (M,3,3)
    m = K[None] @ cols
    diag = m.new_tensor([cutoff * cutoff, cutoff * cutoff, -1.0])
    q = (m * diag[None, None, :]) @ m.transpose(1, 2)
    q00, q11, q02, q12, q22 = q[:, 0, 0], q[:, 1, 1], q[:, 0, 2], q[:, 1, 2], q[:, 2, 2]
    bounded = q22 < 0
    q22s = torch.where(bounded, q22, -torch.ones_like(q22))
    hx = torch.sqrt((q02 * q02 - q00 * q22s).clamp_min(0.0)) / q22s.abs()
    hy = torch.sqrt((q12 * q12 - q11 * q22s).clamp_min(0.0)) / q22s.abs()
    radius = torch.maximum(torch.maximum(hx, hy), torch.full_like(hx, cutoff * 0.707106))
    return torch.where(bounded, radius, torch.zeros_like(radius))


def canonical_screen_radii(scene: ComposedScene, n: int, K: Tensor) -> Tensor:
    """(n,) largest screen radius of each canonical surfel over the copies in ``scene`` (all active instances)."""
    with torch.no_grad():
        radii = screen_radii(scene.means, scene.quats, scene.scales, K)
        out = torch.zeros(n, device=radii.device, dtype=radii.dtype)
        return out.scatter_reduce(0, scene.canonical_index, radii, reduce="amax", include_self=True)


def densify_and_prune(
    surfels: CanonicalSurfels,
    optimizer: Optional[torch.optim.Optimizer],
    state: DensityState,
    config: DensityConfig,
    extent: float,
    prune_big: bool,
    radii: Callable[[], Tensor],
) -> Densification:
    """One densification: clone, split, prune (in this order, as 3DGS), statistics reset.

    ``radii``: () -> (N,) canonical screen radii of the surfels at pruning time (only called when
    ``prune_big``). Split children are drawn from ``state.generator``.
    """
    n0 = surfels.n
    grads = mean_gradient(state)
    with torch.no_grad():
        max_scale = torch.exp(surfels.params["log_scales"]).max(dim=-1).values
    high = grads >= config.grad_threshold
    small = max_scale <= config.clone_scale * extent
    candidates = high & (grads > 0)
    # Each clone adds one surfel, each split adds two and removes one: both +1.
    budget = max(int(config.max_surfels) - n0, 0)
    if int(candidates.sum()) > budget:
        order = torch.argsort(torch.where(candidates, grads, torch.full_like(grads, -1.0)), descending=True)
        limited = torch.zeros_like(candidates)
        limited[order[:budget]] = True
        candidates = candidates & limited
    clone = candidates & small
    split = candidates & ~small
    optim_ops.duplicate(surfels, optimizer, clone)
    n_clone = int(clone.sum())
    # The clones were appended; they are not split (3DGS pads the split mask with False).
    split_padded = torch.cat([split, torch.zeros(n_clone, dtype=torch.bool, device=split.device)])
    optim_ops.split(surfels, optimizer, split_padded, generator=state.generator)

    with torch.no_grad():
        prune = torch.sigmoid(surfels.params["opacity_logits"]) < config.prune_opacity
        if prune_big:
            world = torch.exp(surfels.params["log_scales"]).max(dim=-1).values > config.prune_world_scale * extent
            screen = radii() > config.prune_screen_px
            prune = prune | world | screen
        if bool(prune.all()):
            # Never prune everything: an empty canonical object cannot recover.
            keep_best = torch.argmax(surfels.params["opacity_logits"])
            prune[keep_best] = False
    optim_ops.remove(surfels, optimizer, prune)
    state.clear(surfels.n)
    state.densifications += 1
    done = Densification(cloned=n_clone, split=int(split.sum()), pruned=int(prune.sum()), surfels=surfels.n)
    state.history.append(done)
    return done


class DensityStrategy:
    """Multi-instance (or standard) ADC with explicit state; see the module docstring.

    Args:
        config: ``callbacks.adc`` (``mode`` multi_instance or standard).
        seed: the run's seed (the split children's generator starts at seed + 101).
    """

    def __init__(self, config: DensityConfig, seed: int) -> None:
        if config.mode not in MODES or config.mode == "off":
            raise ConfigError(f"adc.mode must be one of {MODES[:2]} for density control, got {config.mode!r}")
        self.config = config
        self.seed = int(seed)
        self._warned = False

    def initialize_state(self, n: int, device: torch.device | str = "cpu") -> DensityState:
        """Zero statistics for ``n`` canonical surfels."""
        return DensityState.zeros(n, device, torch.Generator().manual_seed(self.seed + 101))

    def step_post_backward(
        self,
        surfels: CanonicalSurfels,
        optimizer: Optional[torch.optim.Optimizer],
        state: DensityState,
        events: Events,
        info: RenderInfo,
        extent: float,
        compose_all: Callable[[], ComposedScene],
    ) -> DensityChange:
        """Gather the statistics of the step just taken, then densify / reset where ``events`` say.

        ``compose_all``: () -> G_multi of all active instances (for the screen radii of a
        pruning step). Returns what changed.
        """
        change = DensityChange()
        if not events.gather:
            return change
        device = surfels.params["means"].device
        if state.grad_sum.shape[0] != surfels.n or state.grad_sum.device != device:
            state.clear(surfels.n, device)  # N changed outside density control (a new geometry)
        if _check_info(info, surfels.n):
            accumulate(state, info.means2d.grad, info.visible, info.canonical_index, self.config.mode)
        elif not self._warned:
            # Without the positional gradient ADC can only prune; say so once rather than silently.
            log.warning("adc: step %d has no means2d gradient of the current surfels to accumulate", events.step)
            self._warned = True
        if events.densify:
            change.densification = densify_and_prune(
                surfels, optimizer, state, self.config, extent, events.prune_big,
                lambda: canonical_screen_radii(compose_all(), surfels.n, info.K))
            log.debug("adc step %d: %s", events.step, change.densification)
        if events.opacity_reset:
            optim_ops.reset_opacity(surfels, optimizer, self.config.reset_opacity)
            state.resets += 1
            change.opacity_reset = True
        return change


__all__ = ["DensityStrategy", "DensityState", "DensityChange", "Densification", "RenderInfo", "accumulate",
           "mean_gradient", "densify_and_prune", "screen_radii", "canonical_screen_radii", "MODES"]
