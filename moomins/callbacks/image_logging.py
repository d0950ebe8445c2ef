"""TensorBoard images of a run and its final mesh.

Scalars (every loss term, the surfel count, the active instances, ADC and removal events) are
logged by the system's training step; MRE/MTE/d_c by the evaluation callback.
This module adds what needs a render or a mesh:

* :class:`ImageLogging`: every ``every_n_steps`` steps (and at the end) one render of all active
  instances without dropout over a black background, masked as in training (Eqs. 1–3 with
  Q = all active), logged as TensorBoard images ``images/target`` (I_mask^ref), ``images/render``
  (I_mask^est), ``images/error`` (per-pixel L1 inside the visible masks of the active instances),
  ``images/instance_error`` (each active instance's visible mask filled with its e_q, the error
  robust instance removal thresholds, relative to the largest), ``images/alpha`` and
  ``images/normals`` (camera-frame unit normals mapped to [0, 1]); at the end the final mesh as a
  TensorBoard mesh summary ``mesh/final`` (when a mesh evaluator made one).

The render is the one robust instance removal compares with the photo
(:func:`moomins.strategy.removal.render_masked`).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any, Optional

import lightning as L
import numpy as np
import torch
from torch import Tensor

from moomins.callbacks.mesh_eval import MeshEvaluator
from moomins.strategy.removal import CheckRender, per_instance_errors, render_masked

if TYPE_CHECKING:
    from moomins.models.system import MooMInsSystem

log = logging.getLogger("moomins")


def _to_rgb(image: Tensor) -> Tensor:
    """(H,W,C) with C in {1,3} (or more: the first 3) → (H,W,3) in [0,1]."""
    image = image.detach().float().cpu()
    if image.shape[-1] == 1:
        image = image.expand(*image.shape[:2], 3)
    return image[..., :3].clamp(0.0, 1.0)


def heatmap(values: Tensor, valid: Optional[Tensor] = None) -> Tensor:
    """(H,W) ≥ 0 values → (H,W,3) a black–red–yellow–white ramp over [0, max]; invalid pixels black."""
    v = values.detach().float().cpu()
    if valid is not None:
        v = torch.where(valid, v, torch.zeros_like(v))
    top = float(v.max()) if v.numel() else 0.0
    x = (v / top).clamp(0, 1) if top > 0 else torch.zeros_like(v)
    rgb = torch.stack([(3 * x).clamp(0, 1), (3 * x - 1).clamp(0, 1), (3 * x - 2).clamp(0, 1)], dim=-1)
    if valid is not None:
        rgb = torch.where(valid[..., None], rgb, torch.zeros_like(rgb))
    return rgb


def diagnostic_images(check: CheckRender, visible: Tensor) -> dict[str, Tensor]:
    """The (H,W,3) images of one masked render (see the module docstring)."""
    estimate, reference = check.estimate, check.targets.target
    raster = check.raster
    kept = check.targets.kept_index
    inside = visible[kept].any(dim=0)
    l1 = (estimate - reference).abs().mean(dim=-1)
    errors = per_instance_errors(estimate, reference, visible, kept)
    per_instance = torch.zeros(l1.shape)
    for q, e in zip(kept.tolist(), errors.tolist()):
        if np.isfinite(e):
            per_instance[visible[q]] = float(e)
    alpha = raster.alpha.detach().float().cpu()
    normal = raster.normal.detach().float().cpu() / alpha.clamp_min(1e-6)
    normal = torch.where(alpha > 1e-3, normal * 0.5 + 0.5, torch.zeros_like(normal))
    return {
        "target": _to_rgb(reference),
        "render": _to_rgb(estimate),
        "error": heatmap(l1, inside),
        "instance_error": heatmap(per_instance, inside),
        "alpha": _to_rgb(alpha),
        "normals": normal.clamp(0.0, 1.0),
    }


class ImageLogging(L.Callback):
    """TensorBoard images every ``every_n_steps`` steps and at the end; the final mesh.

    Args:
        image (H,W,C), visible (J,H,W), amodal (J,H,W): the scene arrays.
        every_n_steps: 0 logs only at the end.
        mesh_source: the mesh evaluator whose "final" mesh is logged (None: no mesh).
        log_mesh: log that mesh.
    """

    def __init__(self, image: np.ndarray, visible: np.ndarray, amodal: np.ndarray, every_n_steps: int,
                 mesh_source: Optional[MeshEvaluator], log_mesh: bool) -> None:
        self.image = torch.as_tensor(np.asarray(image)).float()
        self.visible = torch.as_tensor(np.asarray(visible)).bool()
        self.amodal = torch.as_tensor(np.asarray(amodal)).bool()
        self.every_n_steps = int(every_n_steps)
        self.mesh_source = mesh_source
        self.log_mesh = bool(log_mesh)
        self.logged_steps: list[int] = []

    @staticmethod
    def _writer(system: "MooMInsSystem") -> Any:
        experiment = getattr(system.logger, "experiment", None) if system.logger is not None else None
        return experiment if hasattr(experiment, "add_image") else None

    def log_images(self, system: "MooMInsSystem", step: int, tag: str = "images") -> dict[str, Tensor]:
        active = system.poses.active.detach().cpu().bool()
        check = render_masked(lambda kept: system.check_render(kept, step), self.image, self.visible, self.amodal,
                              active)
        images = diagnostic_images(check, self.visible)
        writer = self._writer(system)
        if writer is not None:
            for name, picture in images.items():
                writer.add_image(f"{tag}/{name}", picture, global_step=step, dataformats="HWC")
        self.logged_steps.append(step)
        return images

    def on_train_batch_end(self, trainer: L.Trainer, system: "MooMInsSystem", outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        step = int(trainer.global_step)
        if self.every_n_steps > 0 and step % self.every_n_steps == 0 and step < trainer.max_steps:
            self.log_images(system, step)

    def on_train_end(self, trainer: L.Trainer, system: "MooMInsSystem") -> None:
        step = int(trainer.global_step)
        self.log_images(system, step)
        writer = self._writer(system)
        mesh = self.mesh_source.meshes.get("final") if self.mesh_source is not None else None
        if writer is not None and self.log_mesh and mesh is not None and len(mesh.faces) > 0:
            vertices = torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32)[None]
            faces = torch.as_tensor(np.asarray(mesh.faces), dtype=torch.int32)[None]
            writer.add_mesh("mesh/final", vertices=vertices, faces=faces, global_step=step)


__all__ = ["ImageLogging", "diagnostic_images", "heatmap"]
