"""Each instance's depth by render and compare (moomins; not in the paper).

Why. The image-plane position of an instance is fixed by its mask to a fraction of a pixel, but
its depth only by the SIZE of its silhouette and texture, whose gradient is weak: after a
1200-step staged run on 40 dice the lateral error was 0.2 mm RMS and the depth error 27.6 mm
(per-instance depth ratios scattered by 2.6 %), and 150 more steps of the poses alone at a
constant rate of 1e-3 moved the MTE by 2 mm only (issue 11's note). A depth is one number per
instance, so it can be searched directly.

How. At the schedule's steps every active instance's translation is scaled along its viewing
ray, t_j -> (1 + s) t_j, which keeps the projection of its origin where it is, for the candidates
s on an even grid over [-span, span]. One render per candidate moves all instances at once (no
dropout, black background, masked as a training step masks it: :func:`render_masked`); instance
j is scored on its own *cell* only, the pixels nearer to its visible mask than to any other and
at most ``margin_rel`` x the typical instance size outside it (the Voronoi cells of the masks),
so that the instances' scores do not mix:

    e_j(s) = mean over cell_j of [ L1(I_mask^est, I_mask^ref) + w |alpha keep - M_v| ]

(colour L1 averaged over channels; keep as Eqs. 2-3: pixels of kept instances hidden by
something else do not count). Each instance takes the minimum of a parabola through its best
candidate and its two neighbours, clamped to the grid; a move that does not lower e_j in a last
render is undone. Only the translations change (``optim_ops.set_translations``); Adam's moments
are kept, as the change is small and the gradients' statistics still hold.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from moomins.configs.callbacks import DepthSearchConfig
from moomins.errors import ConfigError
from moomins.masking import MaskedTargets
from moomins.models import optim_ops
from moomins.models.poses import InstancePoses
from moomins.strategy.removal import RenderFn, render_masked

log = logging.getLogger("moomins")


@dataclass
class DepthSearchState:
    """Every search of a run: (step, instances moved, median |s| of the moved ones)."""

    searches: list[tuple[int, int, float]] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"searches": [list(entry) for entry in self.searches]}

    @staticmethod
    def from_dict(values: dict) -> "DepthSearchState":
        return DepthSearchState([(int(a), int(b), float(c)) for a, b, c in values.get("searches", [])])


@dataclass
class DepthSearchResult:
    """One search: the chosen relative depth change s_j (J,) (0: unchanged or inactive) and e_j before/after."""

    change: Tensor
    before: Tensor
    after: Tensor

    @property
    def moved(self) -> Tensor:
        return self.change != 0

    def scalars(self) -> dict[str, float]:
        moved = self.moved
        return {
            "depth_search/moved": float(moved.sum()),
            "depth_search/median_change": float(self.change[moved].abs().median()) if moved.any() else 0.0,
            "depth_search/error_before": float(torch.nanmean(self.before)),
            "depth_search/error_after": float(torch.nanmean(self.after)),
        }


def instance_cells(visible: Tensor, margin_px: float) -> Tensor:
    """(H,W) long: the instance whose visible mask is nearest to each pixel, -1 farther than
    ``margin_px`` from every mask (Euclidean distance transform; visible (J,H,W) bool, disjoint)."""
    visible = visible.bool().cpu().numpy()
    label = np.full(visible.shape[1:], -1, dtype=np.int64)
    for j in range(visible.shape[0]):
        label[visible[j]] = j
    if not (label >= 0).any():
        return torch.as_tensor(label)
    distance, (rows, cols) = ndimage.distance_transform_edt(label < 0, return_indices=True)
    cells = label[rows, cols]
    cells[distance > margin_px] = -1
    return torch.as_tensor(cells)


def cell_errors(estimate: Tensor, targets: MaskedTargets, alpha: Tensor, cells: Tensor, J: int,
                mask_weight: float) -> Tensor:
    """e_j (J,) of the module docstring; estimate (H,W,C) I_mask^est, alpha (H,W,1); NaN for an empty cell."""
    keep = (1.0 - targets.m_diff_kept) * (1.0 - targets.m_v_drop)
    error = (estimate - targets.target).abs().mean(dim=-1)
    error = error + mask_weight * (alpha[..., 0] * keep - targets.m_v_kept).abs()
    inside = cells >= 0
    index = cells[inside]
    total = torch.zeros(J, dtype=error.dtype).index_add_(0, index, error[inside])
    area = torch.zeros(J, dtype=error.dtype).index_add_(0, index, torch.ones_like(error[inside]))
    return torch.where(area > 0, total / area.clamp_min(1.0), torch.full_like(total, float("nan")))


def parabola_minimum(offsets: Tensor, errors: Tensor) -> Tensor:
    """(J,) the minimum of the parabola through each column's best of ``errors`` (F,J) and its two
    neighbours, on the even grid ``offsets`` (F,); the best grid point where the parabola opens
    downwards, clamped to the grid."""
    F = offsets.shape[0]
    best = torch.nan_to_num(errors, nan=float("inf")).argmin(dim=0)
    centre = best.clamp(1, F - 2)
    columns = torch.arange(errors.shape[1])
    left, middle, right = errors[centre - 1, columns], errors[centre, columns], errors[centre + 1, columns]
    curvature = left - 2.0 * middle + right
    shift = torch.where(curvature > 0, 0.5 * (left - right) / curvature.clamp_min(1e-30), torch.zeros_like(middle))
    step = offsets[1] - offsets[0]
    vertex = offsets[centre] + shift.clamp(-1.0, 1.0) * step
    at_edge = (best == 0) | (best == F - 1)
    return torch.where(at_edge | ~torch.isfinite(vertex), offsets[best], vertex).clamp(offsets[0], offsets[-1])


class DepthSearchStrategy:
    """The search of the module docstring at the schedule's depth-search steps.

    Args:
        config: the grid and the cell size.
        image (H,W,C), visible (J,H,W), amodal (J,H,W): the scene (``MultiInstanceScene`` arrays).
        object_px: the typical instance size in pixels (:func:`moomins.build.typical_instance_size_px`).
    """

    def __init__(self, config: DepthSearchConfig, image: np.ndarray, visible: np.ndarray, amodal: np.ndarray,
                 object_px: float) -> None:
        if int(config.candidates) < 3 or int(config.candidates) % 2 == 0:
            raise ConfigError(f"callbacks.depth_search.candidates must be odd and at least 3, got {config.candidates}")
        if not 0.0 < float(config.span) < 0.5:
            raise ConfigError(f"callbacks.depth_search.span must be in (0, 0.5), got {config.span}")
        self.config = config
        self.image = torch.as_tensor(np.asarray(image)).float()
        self.visible = torch.as_tensor(np.asarray(visible)).bool()
        self.amodal = torch.as_tensor(np.asarray(amodal)).bool()
        self.J = int(self.visible.shape[0])
        self.cells = instance_cells(self.visible, float(config.margin_rel) * float(object_px))
        self.offsets = torch.linspace(-float(config.span), float(config.span), int(config.candidates))

    def initialize_state(self) -> DepthSearchState:
        return DepthSearchState()

    def errors(self, render: RenderFn, active: Tensor) -> Tensor:
        """e_j (J,) of the current poses (NaN for inactive instances), from one render."""
        check = render_masked(render, self.image, self.visible, self.amodal, active)
        errors = cell_errors(check.estimate, check.targets, check.raster.alpha.detach().cpu(), self.cells, self.J,
                             float(self.config.mask_weight))
        return torch.where(active, errors, torch.full_like(errors, float("nan")))

    def step_post_backward(self, poses: InstancePoses, state: DepthSearchState, step: int,
                           render: RenderFn) -> DepthSearchResult:
        """Search every active instance's depth (module docstring), apply the moves that help, log."""
        active = poses.active.detach().cpu().bool()
        with torch.no_grad():
            start = poses.trans.detach().clone()
            scored = []
            for offset in self.offsets.tolist():
                optim_ops.set_translations(poses, start * (1.0 + offset))
                scored.append(self.errors(render, active))
            table = torch.stack(scored)  # (F, J)
            change = torch.where(active, parabola_minimum(self.offsets, table), torch.zeros(self.J))
            optim_ops.set_translations(poses, start * (1.0 + change.to(start))[:, None])
            after = self.errors(render, active)
            before = table[int(self.config.candidates) // 2]
            worse = ~(after < before)  # includes NaN: an instance without a cell is left alone
            change = torch.where(worse, torch.zeros_like(change), change)
            optim_ops.set_translations(poses, start * (1.0 + change.to(start))[:, None])
            after = torch.where(worse, before, after)
        result = DepthSearchResult(change, before, after)
        moved = int(result.moved.sum())
        median = float(change[result.moved].abs().median()) if moved else 0.0
        state.searches.append((int(step), moved, median))
        log.info("depth search at step %d: %d of %d active instances moved along their rays (median |change| "
                 "%.2f %%), cell error %.4f -> %.4f", step, moved, int(active.sum()), 100.0 * median,
                 float(torch.nanmean(before)), float(torch.nanmean(after)))
        return result


__all__ = ["DepthSearchStrategy", "DepthSearchState", "DepthSearchResult", "instance_cells", "cell_errors",
           "parabola_minimum"]
