"""Render-and-compare pose recovery of single instances (issue 12, item 3).

An instance whose rotation is far from the truth (a wrong SfM registration, a guess for an
unregistered instance, a flip) sits in a local minimum that gradients do not leave: the
refinement's convergence radius is about 15 degrees. Robust removal then takes it out, and the
object loses its views. Here such an instance gets a second chance: its rotation is searched over
all of SO(3) by rendering the current canonical object alone into a crop around its mask and
comparing the render with the photo there.

* **Crop.** The bounding box of the instance's visible mask, grown by ``margin_rel`` x its size,
  resampled (area average) so that its longer side has at most ``crop_px`` pixels; the crop's
  camera is K shifted to the box and scaled (a pixel centre at (u, v) stays one: OpenCV's
  convention, ``docs/conventions.md``). Pixels of OTHER instances' visible masks do not count:
  the instance may lie behind them.
* **Error** of a candidate: the mean over the counted pixels of the colour L1 between the render
  (premultiplied, over black) and the photo on the instance's mask (black elsewhere), plus
  ``mask_weight`` x |alpha - M_v,j|.
* **Coarse grid.** ``views`` directions of the object (a Fibonacci sphere) turned towards the
  camera, each at ``inplane`` angles about the optical axis: views x inplane rotations, rendered
  with the ``coarse_surfels`` most opaque surfels (scales grown so that they cover the same area),
  which is what makes the grid affordable.
* **Refinement.** The ``top_k`` best candidates, with the whole object, by a pattern search of
  small rotations about the camera's axes (``refine_deg``, halving), keeping what lowers the error.
* **Decision.** The best rotation replaces the current one when its error is below
  ``accept`` x the current rotation's (refined the same way, so that the comparison is fair).

Translation is not searched: the training step has fitted the instance's image-plane position to
its mask long before a removal check, and its depth is searched by
:mod:`moomins.strategy.depth_search`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import torch
from torch import Tensor

from moomins.configs.callbacks import RecoveryConfig
from moomins.errors import ConfigError
from moomins.geometry import axis_angle_to_matrix, fibonacci_sphere

log = logging.getLogger("moomins")

# (R (1,3,3), t (1,3), crop camera K (3,3), width, height, coarse) -> (C_pre (h,w,C), alpha (h,w,1)):
# :meth:`MooMInsSystem.render_object`
PASSES_PER_STEP = 3  # a pattern search's passes at one step size: bounds the renders of a search
ObjectRenderFn = Callable[[Tensor, Tensor, Tensor, int, int, bool], tuple[Tensor, Tensor]]


@dataclass
class InstanceCrop:
    """What one instance's candidates are compared with (see the module docstring)."""

    j: int
    K: Tensor  # (3,3) the crop's camera
    width: int
    height: int
    target: Tensor  # (h,w,C) the photo on M_v,j, 0 elsewhere
    mask: Tensor  # (h,w) M_v,j (area fractions after resampling)
    counted: Tensor  # (h,w) bool: not another instance's visible mask


@dataclass
class RecoveryResult:
    """One instance's search: the best rotation, its error, the current rotation's, renders, seconds."""

    j: int
    R: Tensor
    error: float
    current_error: float
    renders: int
    seconds: float
    accepted: bool


def instance_crop(image: np.ndarray, visible: np.ndarray, j: int, K: np.ndarray, margin_rel: float,
                  max_side: int) -> InstanceCrop:
    """The crop of instance ``j`` (module docstring); image (H,W,C), visible (J,H,W) bool, K (3,3)."""
    ys, xs = np.nonzero(visible[j])
    if len(xs) == 0:
        raise ValueError(f"instance {j} has an empty visible mask")
    H, W = visible.shape[1:]
    size = math.sqrt(len(xs))
    pad = int(math.ceil(margin_rel * size))
    x0, x1 = max(int(xs.min()) - pad, 0), min(int(xs.max()) + pad + 1, W)
    y0, y1 = max(int(ys.min()) - pad, 0), min(int(ys.max()) + pad + 1, H)
    scale = min(1.0, float(max_side) / max(x1 - x0, y1 - y0))
    width, height = max(int(round((x1 - x0) * scale)), 1), max(int(round((y1 - y0) * scale)), 1)
    sx, sy = width / (x1 - x0), height / (y1 - y0)

    def resample(array: np.ndarray) -> np.ndarray:
        box = np.ascontiguousarray(array[y0:y1, x0:x1].astype(np.float32))
        return cv2.resize(box, (width, height), interpolation=cv2.INTER_AREA).reshape(height, width, -1)

    own = visible[j].astype(np.float32)
    others = (visible.any(axis=0) & ~visible[j]).astype(np.float32)
    target = resample(np.asarray(image, np.float32) * own[..., None])
    crop_K = np.array(K, dtype=np.float64).copy()
    # pixel centres stay pixel centres: u' + 0.5 = s (u - x0 + 0.5)
    crop_K[0] = [K[0, 0] * sx, K[0, 1] * sx, sx * (K[0, 2] - x0 + 0.5) - 0.5]
    crop_K[1] = [K[1, 0] * sy, K[1, 1] * sy, sy * (K[1, 2] - y0 + 0.5) - 0.5]
    return InstanceCrop(j=j, K=torch.as_tensor(crop_K, dtype=torch.float32), width=width, height=height,
                        target=torch.as_tensor(target), mask=torch.as_tensor(resample(own)[..., 0]),
                        counted=torch.as_tensor(resample(others)[..., 0] < 0.5))


def crop_error(c_pre: Tensor, alpha: Tensor, crop: InstanceCrop, mask_weight: float) -> float:
    """The error of one candidate's render (C_pre (h,w,C), alpha (h,w,1)) on ``crop``."""
    error = (c_pre - crop.target).abs().mean(dim=-1) + mask_weight * (alpha[..., 0] - crop.mask).abs()
    counted = crop.counted
    return float(error[counted].mean()) if bool(counted.any()) else float("inf")


def rotation_grid(views: int, inplane: int) -> Tensor:
    """(views x inplane, 3,3) object-to-camera rotations: Fibonacci-sphere object directions
    (:func:`moomins.geometry.fibonacci_sphere`) turned to face the camera (onto -z: the camera looks
    along +z), each then turned by ``inplane`` even angles about the optical axis."""
    towards = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    rotations = []
    for direction in fibonacci_sphere(int(views), 0.5, dtype=torch.float64):
        axis = torch.linalg.cross(direction, towards)
        angle = math.atan2(float(axis.norm()), float(direction @ towards))
        axis = axis / axis.norm() if float(axis.norm()) > 1e-9 else torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        align = axis_angle_to_matrix(axis * angle)
        for k in range(int(inplane)):
            spin = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 2.0 * math.pi * k / int(inplane)], dtype=torch.float64))
            rotations.append(spin @ align)
    return torch.stack(rotations).float()


def _axis_turns(degrees: float) -> list[Tensor]:
    """The six rotations by +-``degrees`` about the camera's x, y and z axes."""
    turns = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            vector = torch.zeros(3, dtype=torch.float64)
            vector[axis] = sign * math.radians(degrees)
            turns.append(axis_angle_to_matrix(vector).float())
    return turns


class PoseRecovery:
    """The search of the module docstring for single instances of a scene.

    Args:
        config: the grid, the crop and the acceptance.
        image (H,W,C), visible (J,H,W): the scene; K (3,3) its camera.
    """

    def __init__(self, config: RecoveryConfig, image: np.ndarray, visible: np.ndarray, K: np.ndarray) -> None:
        if int(config.views) < 1 or int(config.inplane) < 1 or int(config.top_k) < 1:
            raise ConfigError("callbacks.pose_recovery.views, inplane and top_k must be at least 1, got "
                              f"{config.views}, {config.inplane}, {config.top_k}")
        if not 0.0 < float(config.accept) <= 1.0:
            raise ConfigError(f"callbacks.pose_recovery.accept must be in (0, 1], got {config.accept}")
        self.config = config
        self.image, self.visible, self.K = np.asarray(image), np.asarray(visible).astype(bool), np.asarray(K)
        self.grid = rotation_grid(int(config.views), int(config.inplane))

    def crop(self, j: int) -> InstanceCrop:
        return instance_crop(self.image, self.visible, j, self.K, float(self.config.margin_rel),
                             int(self.config.crop_px))

    def search(self, render: ObjectRenderFn, j: int, R: Tensor, t: Tensor) -> RecoveryResult:
        """The best rotation of instance ``j`` at translation ``t`` (3,), against its current ``R`` (3,3)."""
        start = time.perf_counter()
        crop = self.crop(j)
        renders = 0

        def error(rotation: Tensor, coarse: bool) -> float:
            nonlocal renders
            renders += 1
            c_pre, alpha = render(rotation[None], t[None], crop.K, crop.width, crop.height, coarse)
            return crop_error(c_pre, alpha, crop, float(self.config.mask_weight))

        with torch.no_grad():
            coarse = torch.tensor([error(rotation, True) for rotation in self.grid])
            best = [self.grid[int(i)] for i in torch.argsort(coarse)[: int(self.config.top_k)]]
            refined = [self._refine(rotation, lambda r: error(r, False)) for rotation in best]
            current = self._refine(R.detach().float(), lambda r: error(r, False))
        winner = min(refined, key=lambda pair: pair[1])
        accepted = winner[1] < float(self.config.accept) * current[1]
        return RecoveryResult(j=j, R=winner[0] if accepted else current[0], error=winner[1],
                              current_error=current[1], renders=renders, seconds=time.perf_counter() - start,
                              accepted=bool(accepted))

    def _refine(self, rotation: Tensor, error: Callable[[Tensor], float]) -> tuple[Tensor, float]:
        """Pattern search of small rotations about the camera axes: at each step size (``refine_deg``,
        halved down to ``refine_min_deg``) up to ``PASSES_PER_STEP`` passes over the six turns."""
        value = error(rotation)
        step = float(self.config.refine_deg)
        while step >= float(self.config.refine_min_deg):
            for _ in range(PASSES_PER_STEP):
                moved = False
                for turn in _axis_turns(step):
                    candidate = turn @ rotation
                    candidate_value = error(candidate)
                    if candidate_value < value:
                        rotation, value, moved = candidate, candidate_value, True
                if not moved:
                    break
            step *= 0.5
        return rotation, value


__all__ = ["PoseRecovery", "RecoveryResult", "InstanceCrop", "instance_crop", "crop_error", "rotation_grid",
           "ObjectRenderFn"]
