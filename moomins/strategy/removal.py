"""Robust instance removal (MooMIns Sec. 4.4, the paper's Eq. robust median).

A single pose outlier (or an instance that is not the canonical object) spoils the shared
reconstruction, so at the steps of the schedule every active instance q is rendered (all active
instances at once, no instance or Gaussian dropout, black background) and its error

    e_q = mean over the pixels of M_v,q of L1(I_mask^ref, I_mask^est)        (Eq. robust median)

is compared with the robust standard deviation sigma_r = median_q(e_q) / 0.6745 (Steger et al.,
the median absolute value of a zero-mean normal variable is 0.6745 sigma). Every q with
e_q > threshold_sigma (2) x sigma_r is removed PERMANENTLY (``optim_ops.remove_instances``; the
datamodule never keeps it again and evaluation leaves it out of MRE/MTE), the worst first, and
never more than ``max_fraction`` (20 %) of ALL instances over the whole run.

I_mask^ref and I_mask^est are the masked reference and render of Eqs. 1–3 with Q = all active
instances and D = the removed ones (:func:`moomins.masking.masked_targets`, exactly as a training
step builds them). The L1 is averaged over colour channels. :class:`RemovalState` holds each
instance's latest e_q (NaN where never evaluated, for metrics.json), the removed instances and
every decision; the system checkpoints it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from moomins.configs.callbacks import RemovalConfig
from moomins.errors import ConfigError
from moomins.masking import MaskedTargets, masked_targets
from moomins.models import optim_ops
from moomins.models.poses import InstancePoses
from moomins.rasterizers import RasterOutput

log = logging.getLogger("moomins")

# Median of |x| for x ~ N(0, sigma^2) is 0.6745 sigma.
MAD_TO_SIGMA = 0.6745

# kept instance indices (Q,) -> (C_pre (H,W,C), the rasterizer's output) of one render without dropout
RenderFn = Callable[[Tensor], tuple[Tensor, RasterOutput]]


@dataclass
class RemovalDecision:
    """What one check decided. ``removed`` are instance indices (J-space), worst first."""

    sigma_r: float
    threshold: float
    outliers: list[int] = field(default_factory=list)
    removed: list[int] = field(default_factory=list)
    recovered: list[int] = field(default_factory=list)  # outliers the pose recovery gave a better pose: kept


@dataclass
class RemovalState:
    """The instance-removal statistics of a run."""

    errors: np.ndarray  # (J,) latest e_q (NaN where never evaluated)
    removed: list[int] = field(default_factory=list)  # by removal, in order
    decisions: list[tuple[int, RemovalDecision]] = field(default_factory=list)  # (step, decision)

    def to_dict(self) -> dict:
        """Plain numbers (a checkpoint is loaded with ``weights_only=True``)."""
        return {"errors": self.errors.tolist(), "removed": list(self.removed),
                "decisions": [(step, vars(decision)) for step, decision in self.decisions]}

    @staticmethod
    def from_dict(values: dict) -> "RemovalState":
        decisions = [(int(step), RemovalDecision(**decision)) for step, decision in values.get("decisions", [])]
        return RemovalState(np.asarray(values["errors"], dtype=float), list(values["removed"]), decisions)


@dataclass
class CheckRender:
    """One render of all active instances without dropout over black, masked as a training step masks it."""

    targets: MaskedTargets  # I_mask^ref and the masks (Q = the active instances)
    estimate: Tensor  # (H,W,C) I_mask^est, on the CPU
    raster: RasterOutput  # the rasterizer's output (alpha, normals, ...)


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
    threshold_sigma: float,
    max_fraction: float,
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


def render_masked(render: RenderFn, image: Tensor, visible: Tensor, amodal: Tensor, active: Tensor) -> CheckRender:
    """One render of all ``active`` (J,) instances over a black background, masked as a training
    step masks it (Eqs. 1–3 with Q = active, D = the rest); tensors on the CPU."""
    targets = masked_targets(image, visible, amodal, active, torch.zeros(image.shape[-1]))
    with torch.no_grad():
        c_pre, raster = render(targets.kept_index)
        estimate = targets.render(c_pre.detach().cpu(), raster.alpha.detach().cpu())
    return CheckRender(targets, estimate, raster)


class RemovalStrategy:
    """Robust instance removal at the schedule's checks (see the module docstring).

    Args:
        config: how strictly (the steps are the schedule's).
        image (H,W,C), visible (J,H,W), amodal (J,H,W): the scene (``MultiInstanceScene`` arrays).
        instance_ids: mask ids for the log (default 0..J-1).
    """

    def __init__(self, config: RemovalConfig, image: np.ndarray, visible: np.ndarray, amodal: np.ndarray,
                 instance_ids: Optional[Sequence[int]] = None) -> None:
        if not 0.0 <= config.max_fraction <= 1.0:
            raise ConfigError(f"instance_removal.max_fraction must be in [0, 1], got {config.max_fraction}")
        self.config = config
        self.image = torch.as_tensor(np.asarray(image)).float()
        self.visible = torch.as_tensor(np.asarray(visible)).bool()
        self.amodal = torch.as_tensor(np.asarray(amodal)).bool()
        self.J = int(self.visible.shape[0])
        self.instance_ids = list(instance_ids) if instance_ids is not None else list(range(self.J))

    def initialize_state(self) -> RemovalState:
        return RemovalState(np.full(self.J, np.nan))

    def instance_errors(self, render: RenderFn, active: Tensor) -> Tensor:
        """(J,) e_q of every ``active`` instance (NaN for the others) from one render of all active ones."""
        check = render_masked(render, self.image, self.visible, self.amodal, active)
        errors = torch.full((active.shape[0],), float("nan"))
        kept = check.targets.kept_index
        errors[kept] = per_instance_errors(check.estimate, check.targets.target, self.visible, kept).float()
        return errors

    def step_post_backward(self, poses: InstancePoses, state: RemovalState, step: int, errors: Tensor,
                           recover: Optional[Callable[[int], bool]] = None) -> RemovalDecision:
        """Record the check's ``errors`` (J,) (:meth:`instance_errors`), remove the outliers, log.

        ``recover(j)`` (:meth:`MooMInsSystem.recover_instance`) is tried on every outlier first: one
        it gives a better pose is kept, not removed (issue 12: a second chance, not only removal)."""
        active = poses.active.detach().cpu().bool()
        errors = errors.detach().cpu().double().numpy()
        evaluated = active.numpy() & np.isfinite(errors)
        state.errors[evaluated] = errors[evaluated]
        decision = select_removals(errors, evaluated, self.J, int((~active).sum()),
                                   self.config.threshold_sigma, self.config.max_fraction)
        if recover is not None:
            decision.recovered = [j for j in decision.outliers if recover(j)]
            decision.removed = [j for j in decision.removed if j not in decision.recovered]
        if decision.removed:
            optim_ops.remove_instances(poses, decision.removed)
            state.removed.extend(decision.removed)
        state.decisions.append((step, decision))
        self._report(step, decision, errors)
        return decision

    def _report(self, step: int, decision: RemovalDecision, errors: np.ndarray) -> None:
        skipped = len(decision.outliers) - len(decision.removed) - len(decision.recovered)
        if decision.recovered:
            log.info("instance removal at step %d: %s recovered by the pose search, kept", step,
                     ", ".join(f"mask {self.instance_ids[j]}" for j in decision.recovered))
        if decision.removed:
            listing = ", ".join(f"mask {self.instance_ids[j]} (e_q {errors[j]:.4f})" for j in decision.removed)
            log.info("instance removal at step %d: sigma_r %.4f, threshold %.4f; removed %s%s", step,
                     decision.sigma_r, decision.threshold, listing,
                     f"; {skipped} more outlier(s) kept by the {self.config.max_fraction:.0%} cap" if skipped else "")
        else:
            log.info("instance removal at step %d: sigma_r %.4f, threshold %.4f; nothing removed%s", step,
                     decision.sigma_r, decision.threshold,
                     f" ({skipped} outlier(s) kept by the cap)" if skipped else "")


def removal_scalars(decision: RemovalDecision, errors: Tensor, poses: InstancePoses) -> dict[str, float]:
    """``removal/<name>`` values of one check, for the run's logger."""
    errors = errors.detach().cpu().double().numpy()
    return {
        "removal/sigma_r": float(decision.sigma_r),
        "removal/removed_now": float(len(decision.removed)),
        "removal/removed_total": float((~poses.active).sum()),
        "removal/median_error": float(np.nanmedian(errors)) if np.isfinite(errors).any() else float("nan"),
    }


__all__ = ["RemovalStrategy", "RemovalState", "RemovalDecision", "CheckRender", "RenderFn", "robust_sigma",
           "select_removals", "per_instance_errors", "render_masked", "removal_scalars", "MAD_TO_SIGMA"]
