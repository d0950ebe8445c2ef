"""Robust instance removal (MooMIns Sec. 4.4, the paper's Eq. robust median).

A single pose outlier (or an instance that is not the canonical object) spoils the shared
reconstruction, so at configured steps every active instance q is rendered (all active instances
at once, no instance or Gaussian dropout, black background) and its error

    e_q = mean over the pixels of M_v,q of L1(I_mask^ref, I_mask^est)        (Eq. robust median)

is compared with the robust standard deviation sigma_r = median_q(e_q) / 0.6745 (Steger et al.,
the median absolute value of a zero-mean normal variable is 0.6745 sigma). Every q with
e_q > threshold_sigma (2) x sigma_r is removed PERMANENTLY (``InstancePoses.remove``; the
datamodule never keeps it again and evaluation leaves it out of MRE/MTE), the worst first, and
never more than ``max_fraction`` (20 %) of ALL instances over the whole run.

I_mask^ref and I_mask^est are the masked reference and render of Eqs. 1–3 with Q = all active
instances and D = the removed ones (``moomins.masking``, exactly as a training step builds them).
The L1 is averaged over colour channels. ``system.removal_errors`` (J,) holds each instance's
latest e_q (NaN where never evaluated) for metrics.json.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import lightning as L
import numpy as np
import torch
from torch import Tensor

from moomins.errors import ConfigError, reject_unknown_keys

log = logging.getLogger("moomins")

# Median of |x| for x ~ N(0, sigma^2) is 0.6745 sigma.
MAD_TO_SIGMA = 0.6745


@dataclass
class RemovalConfig:
    """``callbacks.instance_removal`` (conf/callbacks/default.yaml)."""

    enabled: bool = True
    at_fractions: Sequence[float] = (0.5, 0.7, 0.9)  # of trainer.max_steps
    steps: Sequence[int] = ()  # absolute steps, in addition
    every_n_steps: int = 0  # 0: off
    threshold_sigma: float = 2.0
    max_fraction: float = 0.2


@dataclass
class RemovalDecision:
    """What one check decided. ``removed`` are instance indices (J-space), worst first."""

    sigma_r: float
    threshold: float
    outliers: list[int] = field(default_factory=list)
    removed: list[int] = field(default_factory=list)


def robust_sigma(errors: np.ndarray) -> float:
    """sigma_r = median(e_q) / 0.6745 over the finite errors (the paper's Eq. robust median)."""
    finite = np.asarray(errors, dtype=float)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return float("nan")
    return float(np.median(finite) / MAD_TO_SIGMA)


def select_removals(
    errors: np.ndarray,
    candidates: np.ndarray,
    n_total: int,
    n_removed: int,
    threshold_sigma: float = 2.0,
    max_fraction: float = 0.2,
) -> RemovalDecision:
    """Which of the evaluated instances to remove.

    errors (J,) e_q (NaN where not evaluated); candidates (J,) bool the active, evaluated ones;
    n_total J; n_removed instances removed so far. Outliers are e_q > threshold_sigma x sigma_r
    (sigma_r over the candidates); the worst are removed first until
    floor(max_fraction x n_total) instances are removed in total.
    """
    errors = np.asarray(errors, dtype=float)
    candidates = np.asarray(candidates, dtype=bool) & np.isfinite(errors)
    sigma = robust_sigma(errors[candidates])
    threshold = threshold_sigma * sigma
    if not math.isfinite(threshold):
        return RemovalDecision(sigma, threshold)
    outliers = np.nonzero(candidates & (errors > threshold))[0]
    outliers = outliers[np.argsort(-errors[outliers], kind="stable")]
    cap = int(math.floor(max_fraction * n_total + 1e-9))
    budget = max(cap - int(n_removed), 0)
    return RemovalDecision(sigma, threshold, outliers.tolist(), outliers[:budget].tolist())


def per_instance_errors(estimate: Tensor, reference: Tensor, visible_masks: Tensor, indices: Tensor) -> Tensor:
    """e_q (Q,) = mean L1 (over channels and the pixels of M_v,q) for the instances ``indices``.

    estimate, reference (H,W,C); visible_masks (J,H,W) bool. An empty mask gives NaN.
    """
    l1 = (estimate - reference).abs().mean(dim=-1)  # (H,W)
    masks = visible_masks[indices].to(l1.dtype)  # (Q,H,W)
    area = masks.flatten(1).sum(dim=1)
    total = (masks * l1[None]).flatten(1).sum(dim=1)
    return torch.where(area > 0, total / area.clamp_min(1.0), torch.full_like(total, float("nan")))


def render_masked(system: Any, image: Tensor, visible: Tensor, amodal: Tensor, active: Tensor) -> dict[str, Any]:
    """One render of all ``active`` (J,) instances without dropout over a black background, masked
    as a training step masks it (Eqs. 1–3 with Q = active, D = the rest).

    Returns {"estimate": I_mask^est (H,W,C), "reference": I_mask^ref (H,W,C), "kept_index" (Q,),
    "rendered": the system's render dict}; tensors on the CPU.
    """
    from moomins.masking import aggregate_masks, masked_reference, masked_render

    device = system.K.device
    kept_index = torch.nonzero(active, as_tuple=False).squeeze(1)
    masks = aggregate_masks(visible, amodal, active)
    background = torch.zeros(image.shape[-1])
    warmup = int(getattr(getattr(system, "config", None), "diffuse_warmup_steps", 0))
    with torch.no_grad():
        rendered = system.render(kept_index.to(device), dropout=False,
                                 diffuse_only=int(system.global_step) < warmup)
        c_pre = rendered["c_pre"].detach().cpu()
        alpha = rendered["raster"].alpha.detach().cpu()
        estimate = masked_render(c_pre, alpha, masks["m_diff_kept"], masks["m_v_drop"], background)
        reference = masked_reference(image, masks["m_v_kept"], background)
    return {"estimate": estimate, "reference": reference, "kept_index": kept_index, "rendered": rendered}


def render_errors(system: Any, image: Tensor, visible: Tensor, amodal: Tensor, active: Tensor) -> Tensor:
    """(J,) e_q of every active instance (NaN for the others) from one render of all active ones."""
    masked = render_masked(system, image, visible, amodal, active)
    errors = torch.full((active.shape[0],), float("nan"))
    kept_index = masked["kept_index"]
    errors[kept_index] = per_instance_errors(masked["estimate"], masked["reference"], visible, kept_index).float()
    return errors


class InstanceRemoval(L.Callback):
    """Robust instance removal at the configured steps (see the module docstring).

    Args:
        config: when and how strictly.
        max_steps: the run length (``at_fractions`` are fractions of it).
        image (H,W,C), visible (J,H,W), amodal (J,H,W): the scene (``MultiInstanceScene`` arrays).
        instance_ids: mask ids for the log (default 0..J-1).
        error_fn: (system, active (J,) bool) -> (J,) errors; default :func:`render_errors`.
    """

    def __init__(self, config: RemovalConfig, max_steps: int, image: Any, visible: Any, amodal: Any,
                 instance_ids: Optional[Sequence[int]] = None,
                 error_fn: Optional[Callable[[Any, Tensor], Tensor]] = None) -> None:
        if not 0.0 <= config.max_fraction <= 1.0:
            raise ConfigError(f"instance_removal.max_fraction must be in [0, 1], got {config.max_fraction}")
        self.config = config
        self.check_steps = removal_steps(config, max_steps)
        self.image = torch.as_tensor(np.asarray(image)).float()
        self.visible = torch.as_tensor(np.asarray(visible)).bool()
        self.amodal = torch.as_tensor(np.asarray(amodal)).bool()
        self.J = int(self.visible.shape[0])
        self.instance_ids = list(instance_ids) if instance_ids is not None else list(range(self.J))
        self.error_fn = error_fn or (lambda system, active: render_errors(system, self.image, self.visible,
                                                                          self.amodal, active))
        self.errors = np.full(self.J, np.nan)
        self.removed: list[int] = []  # by this callback, in order
        self.decisions: list[tuple[int, RemovalDecision]] = []

    def on_train_batch_end(self, trainer: L.Trainer, system: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
        step = int(trainer.global_step)
        if self.config.enabled and self.due(step):
            self.check(system, step)

    def due(self, step: int) -> bool:
        every = int(self.config.every_n_steps)
        return step in self.check_steps or (every > 0 and step > 0 and step % every == 0)

    def check(self, system: Any, step: int) -> RemovalDecision:
        """Evaluate e_q for all active instances, remove the outliers, record and log."""
        active = system.poses.active.detach().cpu().bool()
        errors = self.error_fn(system, active).detach().cpu().double().numpy()
        evaluated = active.numpy() & np.isfinite(errors)
        self.errors[evaluated] = errors[evaluated]
        n_removed = int((~active).sum())
        decision = select_removals(errors, evaluated, self.J, n_removed,
                                   self.config.threshold_sigma, self.config.max_fraction)
        if decision.removed:
            system.poses.remove(decision.removed)
            self.removed.extend(decision.removed)
        system.removal_errors = self.errors.copy()
        self.decisions.append((step, decision))
        self._report(system, step, decision, errors)
        return decision

    def _report(self, system: Any, step: int, decision: RemovalDecision, errors: np.ndarray) -> None:
        skipped = len(decision.outliers) - len(decision.removed)
        if decision.removed:
            listing = ", ".join(f"mask {self.instance_ids[j]} (e_q {errors[j]:.4f})" for j in decision.removed)
            log.info("instance removal at step %d: sigma_r %.4f, threshold %.4f; removed %s%s", step,
                     decision.sigma_r, decision.threshold, listing,
                     f"; {skipped} more outlier(s) kept by the {self.config.max_fraction:.0%} cap" if skipped else "")
        else:
            log.info("instance removal at step %d: sigma_r %.4f, threshold %.4f; nothing removed%s", step,
                     decision.sigma_r, decision.threshold,
                     f" ({skipped} outlier(s) kept by the cap)" if skipped else "")
        try:
            logger = system.logger
        except Exception:  # noqa: BLE001 - outside a Trainer
            logger = None
        if logger is not None:
            logger.log_metrics({
                "removal/sigma_r": float(decision.sigma_r),
                "removal/removed_now": float(len(decision.removed)),
                "removal/removed_total": float((~system.poses.active).sum()),
                "removal/median_error": float(np.nanmedian(errors)) if np.isfinite(errors).any() else float("nan"),
            }, step=step)

    def state_dict(self) -> dict[str, Any]:
        return {"errors": self.errors.tolist(), "removed": list(self.removed)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict:
            self.errors = np.asarray(state_dict["errors"], dtype=float)
            self.removed = list(state_dict["removed"])


def removal_steps(config: RemovalConfig, max_steps: int) -> set[int]:
    """The steps (1..max_steps) at which a check runs: fractions of the run plus explicit steps."""
    steps = {int(round(float(f) * max_steps)) for f in config.at_fractions}
    steps |= {int(s) for s in config.steps}
    return {s for s in steps if 0 < s <= max_steps}


def removal_config(cfg: Any) -> RemovalConfig:
    """A :class:`RemovalConfig` from the ``callbacks.instance_removal`` mapping."""
    values = dict(cfg or {})
    reject_unknown_keys("callbacks.instance_removal", values, RemovalConfig)
    for key in ("at_fractions", "steps"):
        if key in values:
            values[key] = tuple(values[key] or ())
    return RemovalConfig(**values)


__all__ = ["RemovalConfig", "RemovalDecision", "InstanceRemoval", "robust_sigma", "select_removals",
           "per_instance_errors", "render_masked", "render_errors", "removal_steps", "removal_config", "MAD_TO_SIGMA"]
