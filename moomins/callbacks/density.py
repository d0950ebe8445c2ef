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
scaled by max_steps / 30000 (:func:`scaled_schedule`):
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
``extent`` is ``system.extent``, the canonical radius the position learning rate also uses.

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
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Optional

import lightning as L
import torch
from torch import Tensor

from moomins.errors import ConfigError, reject_unknown_keys
from moomins.models import optim_ops
from moomins.rasterizers.projection import quaternion_to_matrix

log = logging.getLogger("moomins")

MODES = ("multi_instance", "standard", "off")


@dataclass
class DensityConfig:
    """``callbacks.adc`` (conf/callbacks/default.yaml). Step counts are for ``reference_steps``."""

    mode: str = "multi_instance"
    grad_threshold: float = 0.0002  # tau, NDC units
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    reset_every: int = 3000
    reference_steps: int = 30000
    schedule_scale: Any = "auto"  # "auto" (max_steps / reference_steps) or a number
    min_interval: int = 10  # the scaled densify interval never drops below this many steps
    reset_pause: int = 100  # steps without densification after an opacity reset (not scaled)
    min_reset_every: int = 200  # the scaled reset interval never drops below this
    clone_scale: float = 0.01  # x extent: clone at or below, split above
    prune_opacity: float = 0.05
    reset_opacity: float = 0.01
    prune_world_scale: float = 0.1  # x extent
    prune_screen_px: float = 20.0
    max_surfels: int = 20000
    seed: int = 0


@dataclass
class Schedule:
    """Step positions after scaling to the run length."""

    densify_from: int
    densify_until: int
    densify_every: int
    reset_every: int
    reset_pause: int = 0

    def paused(self, step: int) -> bool:
        """True in the ``reset_pause`` steps strictly after an opacity reset (the reset step itself
        densifies first, as 3DGS does at 3000)."""
        last = (step // self.reset_every) * self.reset_every
        return 0 < last < self.densify_until and 0 < step - last < self.reset_pause


def scaled_schedule(config: DensityConfig, max_steps: int) -> Schedule:
    """The 2DGS schedule (500, 15000, 100, 3000 of 30k steps) scaled to ``max_steps``.

    Start, stop and reset interval scale with the run; the densification interval too but never
    below ``min_interval``; the reset interval never below ``min_reset_every``; the pause after a
    reset does not scale (see the module docstring).
    """
    scale = config.schedule_scale
    scale = max_steps / float(config.reference_steps) if scale in (None, "auto") else float(scale)
    every = max(int(config.min_interval), int(round(config.densify_every * scale)), 1)
    return Schedule(
        densify_from=int(round(config.densify_from * scale)),
        densify_until=int(round(config.densify_until * scale)),
        densify_every=every,
        reset_every=max(every, int(config.min_reset_every), int(round(config.reset_every * scale))),
        reset_pause=int(config.reset_pause),
    )


@dataclass
class DensityState:
    """Explicit statistics, one row per canonical surfel (reset after every densification)."""

    grad_sum: Tensor  # (N,) sum of gradient norms (numerator of Eq. tau_new / tresh)
    count: Tensor  # (N,) number of visibilities (denominator)
    resets: int = 0  # opacity resets done
    densifications: int = 0
    history: list = field(default_factory=list)  # one dict per densification (counts)

    @staticmethod
    def zeros(n: int, device: torch.device | str = "cpu") -> "DensityState":
        return DensityState(torch.zeros(n, device=device), torch.zeros(n, device=device))

    def clear(self, n: int) -> None:
        device = self.grad_sum.device
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)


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


def canonical_screen_radii(system: Any) -> Tensor:
    """(N,) largest screen radius of each canonical surfel over all active instances."""
    with torch.no_grad():
        active = torch.nonzero(system.poses.active, as_tuple=False).squeeze(1)
        scene = system.compose(active, dropout=False)
        radii = screen_radii(scene.means, scene.quats, scene.scales, system.K)
        out = torch.zeros(system.surfels.n, device=radii.device, dtype=radii.dtype)
        return out.scatter_reduce(0, scene.canonical_index, radii, reduce="amax", include_self=True)


def densify_and_prune(
    system: Any,
    state: DensityState,
    config: DensityConfig,
    prune_big: bool,
    generator: Optional[torch.Generator] = None,
) -> dict[str, int]:
    """One densification: clone, split, prune (in this order, as 3DGS), statistics reset.

    Returns the counts {"cloned", "split", "pruned", "surfels"}.
    """
    surfels = system.surfels
    optimizer = system.surfel_optimizer()
    extent = float(system.extent)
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
    optim_ops.split(surfels, optimizer, split_padded, generator=generator)

    with torch.no_grad():
        prune = torch.sigmoid(surfels.params["opacity_logits"]) < config.prune_opacity
        if prune_big:
            world = torch.exp(surfels.params["log_scales"]).max(dim=-1).values > config.prune_world_scale * extent
            screen = canonical_screen_radii(system) > config.prune_screen_px
            prune = prune | world | screen
        if bool(prune.all()):
            # Never prune everything: an empty canonical object cannot recover.
            keep_best = torch.argmax(surfels.params["opacity_logits"])
            prune[keep_best] = False
    optim_ops.remove(surfels, optimizer, prune)
    state.clear(surfels.n)
    state.densifications += 1
    counts = {"cloned": n_clone, "split": int(split.sum()), "pruned": int(prune.sum()), "surfels": surfels.n}
    state.history.append(counts)
    return counts


class DensityControl(L.Callback):
    """Multi-instance (or standard) ADC as a Lightning callback; see the module docstring.

    Reads ``system.last_render`` (``means2d`` with its ``.grad``, ``visible``, ``canonical_index``,
    ``n_canonical``) after every training step.
    """

    def __init__(self, config: DensityConfig, max_steps: int) -> None:
        if config.mode not in MODES:
            raise ConfigError(f"adc.mode must be one of {MODES}, got {config.mode!r}")
        self.config = config
        self.schedule = scaled_schedule(config, max_steps)
        self.state: Optional[DensityState] = None
        self.generator = torch.Generator().manual_seed(int(config.seed) + 101)
        self._warned = False

    def _ensure_state(self, system: Any) -> DensityState:
        n = system.surfels.n
        device = system.surfels.params["means"].device
        if self.state is None or self.state.grad_sum.shape[0] != n or self.state.grad_sum.device != device:
            old = self.state
            self.state = DensityState.zeros(n, device)
            if old is not None:
                self.state.resets, self.state.densifications = old.resets, old.densifications
        return self.state

    def on_train_batch_end(self, trainer: L.Trainer, system: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
        events = self.after_step(system, int(trainer.global_step))
        if events:
            _log_metrics(system, {f"adc/{k}": float(v) for k, v in events.items()}, int(trainer.global_step))

    def after_step(self, system: Any, step: int) -> dict[str, int]:
        """Gather statistics of the step just taken (``step`` = steps done), then densify / reset
        where the schedule says so. Returns what happened (empty when nothing)."""
        if self.config.mode == "off":
            return {}
        # While the model holds the surfels' shape fixed (SystemConfig.shape_start_step) there is
        # nothing to densify: ADC's clock starts when the shape is released.
        step -= int(getattr(getattr(system, "config", None), "shape_start_step", 0) or 0)
        if step < 0:
            return {}
        s = self.schedule
        if step >= s.densify_until:
            return {}
        state = self._ensure_state(system)
        render = getattr(system, "last_render", None) or {}
        means2d = render.get("means2d")
        if means2d is not None and means2d.grad is not None and render.get("n_canonical") == system.surfels.n:
            accumulate(state, means2d.grad, render["visible"], render["canonical_index"], self.config.mode)
        elif not self._warned:
            # Without the positional gradient ADC can only prune; say so once rather than silently.
            log.warning("adc: step %d has no means2d gradient of the current surfels to accumulate", step)
            self._warned = True
        events: dict[str, int] = {}
        if step > s.densify_from and step % s.densify_every == 0 and not s.paused(step):
            # 3DGS: the world/screen size pruning starts after the first opacity reset.
            events.update(densify_and_prune(system, state, self.config, prune_big=step > s.reset_every,
                                            generator=self.generator))
            log.debug("adc step %d: %s", step, events)
        if step > 0 and step % s.reset_every == 0:
            optim_ops.reset_opacity(system.surfels, system.surfel_optimizer(), self.config.reset_opacity)
            state.resets += 1
            events["opacity_reset"] = 1
        return events

    def state_dict(self) -> dict[str, Any]:
        if self.state is None:
            return {}
        return {"grad_sum": self.state.grad_sum.cpu(), "count": self.state.count.cpu(),
                "resets": self.state.resets, "densifications": self.state.densifications,
                "generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if not state_dict:
            return
        self.state = DensityState(state_dict["grad_sum"], state_dict["count"], int(state_dict["resets"]),
                                  int(state_dict["densifications"]))
        self.generator.set_state(state_dict["generator"])


def _log_metrics(system: Any, metrics: dict[str, float], step: int) -> None:
    try:
        logger = system.logger
    except Exception:  # noqa: BLE001 - a module outside a Trainer has no logger
        logger = None
    if logger is not None:
        logger.log_metrics(metrics, step=step)


def density_config(cfg: Any, seed: int = 0) -> DensityConfig:
    """A :class:`DensityConfig` from the ``callbacks.adc`` mapping (unknown keys are an error)."""
    values = dict(cfg or {})
    reject_unknown_keys("callbacks.adc", values, DensityConfig, also_allowed=("enabled",))
    if values.pop("enabled", True) is False:
        values["mode"] = "off"
    values.setdefault("seed", seed)
    return DensityConfig(**values)


__all__ = ["DensityConfig", "DensityControl", "DensityState", "Schedule", "scaled_schedule", "accumulate",
           "mean_gradient", "densify_and_prune", "screen_radii", "canonical_screen_radii", "density_config"]
