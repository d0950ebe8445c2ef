"""The MooMIns LightningModule: one training step reads as DESIGN.md's data flow, top to bottom.

It holds the three learnable parts — canonical surfels G_canon, instance poses P and the
illumination U — plus the fixed camera K and a rasterizer chosen by name. The camera and the
composed scene G_multi are never optimised (Sec. 4.4): gradients reach G_canon, P and U only.

Optimisation is manual with ONE Adam whose parameter groups carry their own learning rates
(Adam is per-parameter, so this equals one Adam per group, and Lightning counts one step per
training step). Density control replaces surfel parameters between steps through
``moomins.models.optim_ops``, which keeps the Adam moments aligned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import lightning as L
import torch
from torch import Tensor

from moomins.losses import (
    coarse_to_fine_sigma,
    distortion_loss,
    gaussian_blur,
    mask_bce_loss,
    normal_consistency_loss,
    photometric_loss,
    term_active,
    total_loss,
)
from moomins.masking import masked_render
from moomins.models.compose import ComposedScene, compose_instances, gaussian_dropout_mask
from moomins.models.illumination import Illumination
from moomins.models.poses import InstancePoses
from moomins.models.shading import DeferredShader
from moomins.models.surfels import PARAMETER_NAMES, CanonicalSurfels
from moomins.rasterizers import RasterOutput, get_rasterizer

# The surfels' shape (held fixed before SystemConfig.shape_start_step); albedo and roughness
# are not in it: painting the object while its shape waits is the point of the delay.
SHAPE_GROUPS = ("means", "quats", "log_scales", "opacity_logits")


@dataclass
class LearningRates:
    """Initial (and final, for the exponentially decaying ones) learning rates.

    Surfel rates are 2DGS's; albedo and roughness Spherical Voronoi's; the position rate is
    multiplied by the canonical extent and the pose translation rate is in units of the pose
    module's reference length (see ``poses.py``), so both keep their meaning in any units.
    """

    means: float = 1.6e-4
    means_final: float = 1.6e-6
    quats: float = 1e-3
    log_scales: float = 5e-3
    opacity_logits: float = 0.05
    albedo: float = 2.5e-3
    roughness_logits: float = 6e-3
    pose_rotation: float = 1e-3
    pose_rotation_final: float = 1e-5
    pose_translation: float = 1e-3
    pose_translation_final: float = 1e-5


@dataclass
class SystemConfig:
    """The knobs of the method that the training step itself uses (conf/model/*.yaml)."""

    max_steps: int = 3000
    gaussian_dropout: float = 0.3  # r_i
    diffuse_warmup_steps: int = 700
    lambda_ssim: float = 0.2
    loss_weights: dict = field(default_factory=lambda: {"mask": 1.0, "normal": 0.05, "distortion": 1000.0})
    loss_start: dict = field(default_factory=lambda: {"mask": 0, "normal": 7000, "distortion": 3000})
    normal_depth: str = "median"  # which rendered depth L_n differentiates
    blur_start_px: float = 0.0  # coarse-to-fine: initial blur of images and masks (pixels)
    blur_until_step: int = 0  # ... decaying linearly to none at this step
    coarse_translation_only: bool = False  # while blurred, only translations move
    shape_start_step: int = 0  # surfel geometry (not albedo) is held fixed before this step
    lr: LearningRates = field(default_factory=LearningRates)
    seed: int = 0


def exponential_lr(start: float, end: float, step: int, total: int) -> float:
    """log-linear interpolation start → end over ``total`` steps (3DGS's position schedule)."""
    if total <= 0 or start <= 0 or end <= 0:
        return start
    s = min(max(step / total, 0.0), 1.0)
    return math.exp((1 - s) * math.log(start) + s * math.log(end))


class MooMInsSystem(L.LightningModule):
    """G_canon + P + U rendered by one rasterizer from the fixed camera K."""

    def __init__(
        self,
        surfels: CanonicalSurfels,
        poses: InstancePoses,
        illumination: Illumination,
        K: Tensor,
        width: int,
        height: int,
        rasterizer: str = "auto",
        config: Optional[SystemConfig] = None,
        near: Optional[float] = None,
        far: Optional[float] = None,
    ) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.surfels = surfels
        self.poses = poses
        self.illumination = illumination
        self.shader = DeferredShader(illumination)
        self.config = config or SystemConfig()
        self.register_buffer("K", K.detach().clone().float())
        self.width, self.height = int(width), int(height)
        self.rasterizer_name = rasterizer
        self.rasterize = get_rasterizer(rasterizer)
        depths = poses.matrices()[1][:, 2].detach()
        # near at half the nearest instance depth: nothing real is culled, and the distortion's
        # NDC depth then has about 2DGS's sensitivity for objects of 1/30 the camera distance.
        self.near = float(near if near is not None else 0.5 * depths.min().clamp_min(1e-6))
        self.far = float(far if far is not None else 100.0 * depths.max())
        self.extent = surfels.radius()
        self._dropout_generator = torch.Generator().manual_seed(self.config.seed + 17)
        self.last_render: dict[str, Any] = {}
        # callables(system) run when the coarse phase ends (re-carve the geometry, re-paint).
        self.coarse_end_hooks: list[Any] = []

    # ----------------------------------------------------------------------------- rendering
    def compose(self, kept_index: Tensor, dropout: bool) -> ComposedScene:
        surf = self.surfels.activated()
        R, t = self.poses.matrices()
        rate = self.config.gaussian_dropout if dropout else 0.0
        keep = None
        if rate > 0.0:
            keep = gaussian_dropout_mask(self.surfels.n, rate, self._dropout_generator, self.K.device)
        return compose_instances(surf, R, t, kept_index.to(self.K.device), keep, rate)

    def render(self, kept_index: Tensor, dropout: bool = False, diffuse_only: bool = False) -> dict[str, Any]:
        """Rasterise G_multi once (albedo + roughness as features) and shade it (deferred)."""
        scene = self.compose(kept_index, dropout)
        channels = scene.albedo.shape[1]
        features = torch.cat([scene.albedo, scene.roughness], dim=-1)
        out: RasterOutput = self.rasterize(
            scene.means, scene.quats, scene.scales, scene.opacities, features, self.K,
            self.width, self.height, background=None, near=self.near, far=self.far,
        )
        shaded = self.shader(
            albedo_pre=out.features[..., :channels],
            roughness_pre=out.features[..., channels:channels + 1],
            alpha=out.alpha,
            normal=out.normal,
            depth=out.depth,
            K=self.K,
            diffuse_only=diffuse_only,
        )
        return {"raster": out, "scene": scene, "c_pre": shaded["color"], "shading": shaded}

    # ------------------------------------------------------------------------------ training
    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        cfg = self.config
        step = int(self.global_step)
        self._apply_lr_schedule(step)
        if step == (cfg.blur_until_step if cfg.coarse_translation_only else 0):
            # The coarse phase moved the instances: whatever was derived from the initial poses
            # (a carved geometry, a painted texture) is derived again from the new ones. Without
            # a translation-only phase that happens once, before the first step.
            for hook in self.coarse_end_hooks:
                hook(self)
        rendered = self.render(batch["kept_index"], dropout=True,
                               diffuse_only=step < cfg.diffuse_warmup_steps)
        out: RasterOutput = rendered["raster"]
        # Eqs. 2–3: the render masked where kept instances are occluded, composited over this
        # step's background; the target (Eq. 1) comes masked from the datamodule.
        estimate = masked_render(rendered["c_pre"], out.alpha, batch["m_diff_kept"], batch["m_v_drop"],
                                 batch["background"])
        target, alpha, m_a_kept, band = batch["target"], out.alpha, batch["m_a_kept"], batch.get("m_a_band")
        sigma = coarse_to_fine_sigma(step, cfg.blur_start_px, cfg.blur_until_step)
        if sigma > 0.0:
            estimate, target, alpha = gaussian_blur(estimate, sigma), gaussian_blur(target, sigma), gaussian_blur(alpha, sigma)
            m_a_kept, band = gaussian_blur(m_a_kept[..., None], sigma)[..., 0], None
        depth_for_normals = out.median_depth if cfg.normal_depth == "median" else out.depth
        # Terms before their start step are not computed at all (the normal term is not cheap).
        compute = {
            "photometric": lambda: photometric_loss(estimate, target, cfg.lambda_ssim),
            "mask": lambda: mask_bce_loss(alpha, m_a_kept, ignore=band),
            "normal": lambda: normal_consistency_loss(out.normal, depth_for_normals, out.alpha, self.K),
            "distortion": lambda: distortion_loss(out.distortion),
        }
        terms = {name: (f() if term_active(name, step, cfg.loss_start) else None) for name, f in compute.items()}
        loss, weighted = total_loss(terms, cfg.loss_weights, step, cfg.loss_start)

        optimizer = self.optimizers()
        optimizer.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        optimizer.step()
        # Density control reads these after the step (means2d.grad is not a parameter's grad,
        # so zero_grad leaves it alone).
        self.last_render = {
            "means2d": out.means2d,
            "visible": out.visible,
            "canonical_index": rendered["scene"].canonical_index,
            "n_canonical": self.surfels.n,
            "width": self.width,
            "height": self.height,
        }
        self.log("loss/total", loss.detach(), prog_bar=True)
        for name, value in weighted.items():
            self.log(f"loss/{name}", value.detach())
        self.log("surfels", float(self.surfels.n), prog_bar=True)
        self.log("blur_px", sigma)
        self.log("instances_active", float(self.poses.active.sum()))
        return loss.detach()

    # ------------------------------------------------------------------------ optimisation
    def parameter_groups(self) -> list[dict[str, Any]]:
        lr = self.config.lr
        groups = []
        for name in PARAMETER_NAMES:
            rate = getattr(lr, name) * (self.extent if name == "means" else 1.0)
            groups.append({"name": name, "params": [self.surfels.params[name]], "lr": rate})
        groups.append({"name": "pose_rotation", "params": [self.poses.rot6d], "lr": lr.pose_rotation})
        groups.append({"name": "pose_translation", "params": [self.poses.trans], "lr": lr.pose_translation})
        for group in self.illumination.param_groups():
            groups.append({"name": f"light_{group['name']}", "params": list(group["params"]), "lr": group["lr"]})
        return [g for g in groups if g["params"]]

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.parameter_groups(), eps=1e-15)

    def _apply_lr_schedule(self, step: int) -> None:
        lr, total = self.config.lr, self.config.max_steps
        schedules = {
            "means": (lr.means * self.extent, lr.means_final * self.extent),
            "pose_rotation": (lr.pose_rotation, lr.pose_rotation_final),
            "pose_translation": (lr.pose_translation, lr.pose_translation_final),
        }
        coarse = self.config.coarse_translation_only and step < self.config.blur_until_step
        shape_frozen = step < self.config.shape_start_step
        for group in self.optimizer_torch().param_groups:
            group.setdefault("initial_lr", group["lr"])
            if group["name"] in schedules:
                group["lr"] = exponential_lr(*schedules[group["name"]], step, total)
            else:
                group["lr"] = group["initial_lr"]
            # The coarse phase aligns positions on blurred images and masks: rotations and the
            # object would only learn the blur.
            if coarse and group["name"] != "pose_translation":
                group["lr"] = 0.0
            if shape_frozen and group["name"] in SHAPE_GROUPS:
                group["lr"] = 0.0

    def optimizer_torch(self) -> torch.optim.Optimizer:
        """The torch optimizer itself (Lightning wraps it)."""
        optimizer = self.optimizers()
        return getattr(optimizer, "optimizer", optimizer)

    def surfel_optimizer(self) -> torch.optim.Optimizer:
        """The torch optimizer (for density control's parameter surgery)."""
        return self.optimizer_torch()
