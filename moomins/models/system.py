"""The MooMIns LightningModule: a training step reads as docs/conventions.md's, top to bottom.

It holds the three learnable parts — canonical surfels G_canon, instance poses P and the
illumination U — plus the fixed camera K and a rasterizer chosen by name. The camera and the
composed scene G_multi are never optimised (Sec. 4.4): gradients reach G_canon, P and U only.

Optimisation is manual with ONE Adam whose parameter groups carry their own learning rates
(Adam is per-parameter, so this equals one Adam per group, and Lightning counts one step per
training step). What a step uses (blur, frozen groups, warm-up, loss terms, learning rates) and
what happens between steps comes from the run's :class:`~moomins.schedule.Schedule`. After the
optimizer update the strategies run in this order (:meth:`MooMInsSystem.after_update`): density
control (it changes N), robust instance removal, then the depth search of the instances that
remain (:mod:`moomins.strategy`); before a step
renders, the re-initialisers (:mod:`moomins.models.reinitialisers`). Every change of parameters
or optimizer state between steps goes through :mod:`moomins.models.optim_ops`. The strategies'
state and the Gaussian-dropout generator are part of the checkpoint. A step whose loss or any
gradient is not finite changes nothing (:meth:`MooMInsSystem.check_finite`); ten in a row stop
the run (:class:`TrainingDiverged`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any, Optional

import lightning as L
import torch
from torch import Tensor

from moomins.blur import gaussian_blur
from moomins.errors import MoominsError
from moomins.configs.model import ModelConfig
from moomins.losses import (
    distortion_loss,
    mask_bce_loss,
    normal_consistency_loss,
    photometric_loss,
    total_loss,
)
from moomins.masking import MaskedTargets
from moomins.pixel_domain import PixelDomain
from moomins.pixel_losses import distortion_loss_on, mask_bce_loss_on, normal_consistency_loss_on, photometric_loss_on
from moomins.models import optim_ops
from moomins.models.compose import ComposedScene, compose_instances, gaussian_dropout_mask
from moomins.models.illumination import Illumination
from moomins.models.poses import InstancePoses
from moomins.models.reinitialisers import AlbedoPainter, HullBuilder
from moomins.models.shading import DeferredShader
from moomins.models.surfels import PARAMETER_NAMES, CanonicalSurfels
from moomins.rasterizers import RasterInputs, RasterOutput, get_rasterizer
from moomins.schedule import Events, Phase, Schedule
from moomins.strategy.density import DensityState, DensityStrategy, RenderInfo
from moomins.strategy.depth_search import DepthSearchState, DepthSearchStrategy
from moomins.strategy.recovery import PoseRecovery
from moomins.strategy.removal import RemovalState, RemovalStrategy, removal_scalars

log = logging.getLogger("moomins")
MAX_NONFINITE_IN_A_ROW = 10  # then the run stops: it diverged


class TrainingDiverged(MoominsError):
    """``MAX_NONFINITE_IN_A_ROW`` steps in a row had a non-finite loss or gradient."""


@dataclass
class Rendering:
    """One render of G_multi: the rasterizer's G-buffer, the composed scene and the shaded colour on
    the pixels of a domain (every pixel, or those a training step computes: :mod:`moomins.pixel_domain`)."""

    raster: RasterOutput
    scene: ComposedScene
    pixels: PixelDomain
    gbuffer: dict[str, Tensor]  # the raster's per-pixel outputs on ``pixels``, (n, D) each
    c_pre: Tensor  # (n,C) premultiplied shaded colour C_pre, no background
    shading: dict[str, Tensor]  # the shader's outputs (``color``, ``specular``, ``mask``) on ``pixels``

    def on_pixels(self, name: str) -> Tensor:
        """The raster output ``name`` (a :class:`RasterOutput` image) on ``pixels``, (n, D)."""
        if name not in self.gbuffer:
            self.gbuffer[name] = self.pixels.gather(getattr(self.raster, name))
        return self.gbuffer[name]

    def image(self) -> Tensor:
        """(H,W,C) C_pre (0 outside the domain, where nothing is rendered)."""
        return self.pixels.scatter(self.c_pre)


class MooMInsSystem(L.LightningModule):
    """G_canon + P + U rendered by one rasterizer from the fixed camera K.

    Args:
        surfels, poses, illumination: the learnable parts.
        K (3,3), width, height: the camera.
        config: ``model`` (:class:`~moomins.configs.model.ModelConfig`).
        schedule: the run's schedule.
        rasterizer: a backend name (``rasterizer.name``).
        seed: the run's seed (the Gaussian-dropout generator starts at seed + 17).
        near, far: clipping planes (default: half the nearest, 100x the farthest instance depth).
        density, removal, depth_search: the strategies (None: off).
        recovery: the rotation search that gives removal's outliers a second chance (None: off).
        painter, hull: the re-initialisers the schedule's ``reinitialise`` event runs (None: none).
    """

    def __init__(
        self,
        surfels: CanonicalSurfels,
        poses: InstancePoses,
        illumination: Illumination,
        K: Tensor,
        width: int,
        height: int,
        *,
        config: ModelConfig,
        schedule: Schedule,
        rasterizer: str,
        seed: int,
        near: Optional[float] = None,
        far: Optional[float] = None,
        density: Optional[DensityStrategy] = None,
        removal: Optional[RemovalStrategy] = None,
        depth_search: Optional[DepthSearchStrategy] = None,
        recovery: Optional[PoseRecovery] = None,
        painter: Optional[AlbedoPainter] = None,
        hull: Optional[HullBuilder] = None,
    ) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.surfels = surfels
        self.poses = poses
        self.illumination = illumination
        self.shader = DeferredShader(illumination)
        self.config = config
        self.schedule = schedule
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
        self._dropout_generator = torch.Generator().manual_seed(int(seed) + 17)
        self.nonfinite_steps = 0  # steps skipped for a non-finite loss or gradient (metrics.json)
        self.nonfinite_in_a_row = 0
        self.density, self.removal = density, removal
        self.density_state: Optional[DensityState] = density.initialize_state(surfels.n) if density else None
        self.removal_state: Optional[RemovalState] = removal.initialize_state() if removal else None
        self.depth_search = depth_search
        self.recovery = recovery
        self.depth_search_state: Optional[DepthSearchState] = depth_search.initialize_state() if depth_search else None
        self.painter, self.hull = painter, hull

    # ----------------------------------------------------------------------------- rendering
    def compose(self, kept_index: Tensor, dropout: bool) -> ComposedScene:
        surf = self.surfels.activated()
        R, t = self.poses.matrices()
        rate = self.config.gaussian_dropout if dropout else 0.0
        keep = None
        if rate > 0.0:
            keep = gaussian_dropout_mask(self.surfels.n, rate, self._dropout_generator, self.K.device)
        return compose_instances(surf, R, t, kept_index.to(self.K.device), keep, rate)

    def render(self, kept_index: Tensor, dropout: bool = False, diffuse_only: bool = False,
               support: Optional[Tensor] = None) -> Rendering:
        """Rasterise G_multi once (albedo + roughness as features) and shade it (deferred), on every
        pixel, or (``support`` (H,W) bool: where the targets' masks lie) on the domain of the pixels
        that are rendered or in the support."""
        return self.render_scene(self.compose(kept_index, dropout), self.K, self.width, self.height, diffuse_only,
                                 support)

    def render_scene(self, scene: ComposedScene, K: Tensor, width: int, height: int, diffuse_only: bool,
                     support: Optional[Tensor] = None) -> Rendering:
        """:meth:`render` of a composed scene seen by the camera ``K``, ``width`` x ``height`` (the
        system's own, or a crop's: :mod:`moomins.strategy.recovery`)."""
        channels = scene.albedo.shape[1]
        features = torch.cat([scene.albedo, scene.roughness], dim=-1)
        inputs = RasterInputs(scene.means, scene.quats, scene.scales, scene.opacities, features, K,
                              width, height, background=None, near=self.near, far=self.far)
        out = inputs.render(self.rasterize)
        if support is None:
            pixels = PixelDomain.everywhere(height, width, K.device)
        else:
            pixels = PixelDomain.of((out.alpha.detach()[..., 0] > 0) | support)
        rendered = Rendering(raster=out, scene=scene, pixels=pixels, gbuffer={}, c_pre=out.features,
                             shading={})
        feats = rendered.on_pixels("features")
        shaded = self.shader.shade_pixels(
            pixels,
            albedo_pre=feats[:, :channels],
            roughness_pre=feats[:, channels:channels + 1],
            alpha=rendered.on_pixels("alpha"),
            normal=rendered.on_pixels("normal"),
            depth=rendered.on_pixels("depth"),
            K=K,
            diffuse_only=diffuse_only,
        )
        rendered.c_pre, rendered.shading = shaded["color"], shaded
        return rendered

    def check_render(self, kept_index: Tensor, step: int) -> tuple[Tensor, RasterOutput]:
        """(C_pre (H,W,C), raster) of the instances ``kept_index`` without dropout, shaded as training
        step ``step`` shades (the render instance removal and image logging compare with the photo)."""
        with torch.no_grad():
            rendered = self.render(kept_index.to(self.K.device), dropout=False,
                                   diffuse_only=self.schedule.phase(step).diffuse_only)
        return rendered.image(), rendered.raster

    def render_object(self, R: Tensor, t: Tensor, K: Tensor, width: int, height: int,
                      coarse: bool) -> tuple[Tensor, Tensor]:
        """(C_pre (h,w,C), alpha (h,w,1)) of the canonical object at the poses R (Q,3,3), t (Q,3) (not
        the instances'), seen by the camera ``K`` (a crop's), without dropout, diffuse only. ``coarse``:
        only the recovery's ``coarse_surfels`` most opaque surfels, their scales grown by sqrt(N / kept)
        so that they cover about the same area."""
        surf = self.surfels.activated()
        limit = int(self.recovery.config.coarse_surfels) if self.recovery is not None else 0
        if coarse and 0 < limit < surf.means.shape[0]:
            keep = torch.zeros(surf.means.shape[0], dtype=torch.bool, device=surf.means.device)
            keep[torch.topk(surf.opacities.detach(), limit).indices] = True
            grown = dataclasses.replace(surf, scales=surf.scales * math.sqrt(surf.means.shape[0] / limit))
            surf = grown.subset(keep)
        scene = compose_instances(surf, R.to(self.K), t.to(self.K), torch.arange(R.shape[0], device=self.K.device))
        # diffuse only: the specular light's pre-filtered maps are built anew on every render, and the
        # search renders several hundred times (a 31 x 33 crop of 1200 surfels: 2.6 ms diffuse, 15 ms
        # with the specular term, this 2-core machine)
        rendered = self.render_scene(scene, K.to(self.K), int(width), int(height), diffuse_only=True)
        return rendered.image().detach().cpu(), rendered.raster.alpha.detach().cpu()

    def recover_instance(self, j: int, step: int) -> bool:
        """Search instance ``j``'s rotation (:mod:`moomins.strategy.recovery`); True when a better
        one replaced it (its pose moments zeroed)."""
        if self.recovery is None:
            return False
        R, t = self.poses.matrices()
        with torch.no_grad():
            result = self.recovery.search(self.render_object, j, R[j].detach().cpu(), t[j].detach().cpu())
        log.info("pose recovery of instance %d at step %d: error %.4f at its rotation, %.4f at the best of the "
                 "search (%d renders, %.1f s)%s", j, step, result.current_error, result.error, result.renders,
                 result.seconds, ": replaced" if result.accepted else ": kept")
        if result.accepted:
            optim_ops.reset_pose(self.poses, self.optimizer_torch(), j, result.R.to(self.K), t[j].detach())
        return result.accepted

    # ------------------------------------------------------------------------------ training
    def training_step(self, batch: MaskedTargets, batch_idx: int) -> Tensor:
        step = int(self.global_step)
        phase = self.schedule.phase(step)
        self.apply_learning_rates(phase)
        if self.schedule.events(step).reinitialise:
            self.reinitialise()
        # Blurred images are compared on every pixel; sharp ones on the pixels that can differ.
        support = None if phase.blur_px > 0.0 else batch.support()
        rendered = self.render(batch.kept_index, dropout=phase.gaussian_dropout, diffuse_only=phase.diffuse_only, support=support)
        loss, weighted = self.loss(rendered, batch, phase)
        optimizer = self.optimizers()
        optimizer.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        finite = self.check_finite(loss, step)
        if not finite:
            optimizer.zero_grad(set_to_none=True)
        # Adam leaves a parameter without a gradient alone (value and moments), so a non-finite
        # step is a step with no gradients: it counts (the schedule moves on), nothing changes.
        optimizer.step()
        if not finite:  # nor do the strategies see this step's non-finite gradients
            return loss.detach()
        if self.logs_at(step):
            self.log_dict({"loss/total": loss.detach(), "surfels": float(self.surfels.n)}, prog_bar=True)
            self.log_dict({**{f"loss/{name}": value.detach() for name, value in weighted.items()},
                           "blur_px": phase.blur_px, "instances_active": float(self.poses.active.sum())})
        self.after_update(self.schedule.events(step + 1), rendered)
        return loss.detach()

    def check_finite(self, loss: Tensor, step: int) -> bool:
        """Whether the loss and every gradient are finite. A non-finite step is counted and logged;
        the ``MAX_NONFINITE_IN_A_ROW``-th in a row raises :class:`TrainingDiverged`."""
        grads = [p.grad for group in self.optimizer_torch().param_groups for p in group["params"]
                 if p.grad is not None]
        loss_finite = bool(torch.isfinite(loss))
        finite = loss_finite and (not grads or bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()))
        if finite:
            self.nonfinite_in_a_row = 0
            return True
        self.nonfinite_steps += 1
        self.nonfinite_in_a_row += 1
        what = "gradient" if loss_finite else "loss"
        log.warning("step %d: non-finite %s; the step is skipped (%d in a row)", step, what, self.nonfinite_in_a_row)
        if self.nonfinite_in_a_row >= MAX_NONFINITE_IN_A_ROW:
            raise TrainingDiverged(f"training diverged at step {step} ({self.nonfinite_in_a_row} non-finite steps "
                                   f"in a row)")
        return False

    def logs_at(self, step: int) -> bool:
        """Whether training step ``step`` logs its scalars: on the steps whose values the Trainer
        writes (every ``log_every_n_steps``, and the last); Lightning's ``self.log`` was ~3 % of a
        step, and the values of the other steps were collected only to be dropped."""
        trainer = self._trainer
        if trainer is None:
            return True
        every = int(trainer.log_every_n_steps)
        return every > 0 and ((step + 1) % every == 0 or step + 1 >= int(trainer.max_steps))

    def loss(self, rendered: Rendering, targets: MaskedTargets, phase: Phase) -> tuple[Tensor, dict[str, Tensor]]:
        """L of Eq. "Final Loss" for one step, and its weighted terms (0 while a term is off): on the
        rendering's pixels (:mod:`moomins.pixel_losses`), or on whole blurred images while the
        coarse-to-fine blur lasts (then ``rendered`` must cover every pixel)."""
        if phase.blur_px > 0.0:
            return self._blurred_loss(rendered, targets, phase)
        cfg, pixels = self.config.loss, rendered.pixels
        # Eqs. 2–3: the render masked where kept instances are occluded, composited over this
        # step's background; the target (Eq. 1) comes masked from the datamodule.
        on = targets.on(pixels)
        alpha = rendered.on_pixels("alpha")
        estimate = on.render(rendered.c_pre, alpha)
        depth = "median_depth" if self.config.normal_depth == "median" else "depth"
        terms = phase.losses  # a term is not computed before its start step (L_n is not cheap)
        return total_loss({
            "photometric": photometric_loss_on(pixels, estimate, on.target, on.background, cfg.lambda_ssim)
            if terms.photometric else None,
            "mask": mask_bce_loss_on(pixels, alpha, on.m_a_kept, ignore=on.band) if terms.mask else None,
            "normal": normal_consistency_loss_on(pixels, rendered.on_pixels("normal"), rendered.on_pixels(depth),
                                                 alpha, self.K) if terms.normal else None,
            "distortion": distortion_loss_on(pixels, rendered.on_pixels("distortion")) if terms.distortion else None,
        }, vars(cfg.weights))

    def _blurred_loss(self, rendered: Rendering, targets: MaskedTargets,
                      phase: Phase) -> tuple[Tensor, dict[str, Tensor]]:
        """:meth:`loss` with the images, the alpha and the kept amodal masks blurred by ``phase.blur_px``."""
        cfg, out = self.config.loss, rendered.raster
        estimate = gaussian_blur(targets.render(rendered.image(), out.alpha), phase.blur_px)
        target, alpha = gaussian_blur(targets.target, phase.blur_px), gaussian_blur(out.alpha, phase.blur_px)
        m_a_kept = gaussian_blur(targets.m_a_kept[..., None], phase.blur_px)[..., 0]
        depth = out.median_depth if self.config.normal_depth == "median" else out.depth
        on = phase.losses
        return total_loss({
            "photometric": photometric_loss(estimate, target, cfg.lambda_ssim) if on.photometric else None,
            "mask": mask_bce_loss(alpha, m_a_kept) if on.mask else None,
            "normal": normal_consistency_loss(out.normal, depth, out.alpha, self.K) if on.normal else None,
            "distortion": distortion_loss(out.distortion) if on.distortion else None,
        }, vars(cfg.weights))

    def after_update(self, events: Events, rendered: Rendering) -> None:
        """What the schedule asks once ``events.step`` steps are done, in this order: density
        control (it reads this step's positional gradients and changes N), instance removal, then
        the depth search of the instances still active."""
        if self.density is not None and self.density_state is not None:
            info = RenderInfo.of(rendered.raster, rendered.scene, self.surfels.n, self.K, self.width, self.height)
            change = self.density.step_post_backward(self.surfels, self.optimizer_torch(), self.density_state,
                                                     events, info, self.extent, self._compose_active)
            self.log_scalars(change.scalars(), events.step)
        if self.removal is not None and self.removal_state is not None and events.removal_check:
            errors = self.removal.instance_errors(lambda kept: self.check_render(kept, events.step),
                                                  self.poses.active.detach().cpu().bool())
            recover = None if self.recovery is None else (lambda j: self.recover_instance(j, events.step))
            decision = self.removal.step_post_backward(self.poses, self.removal_state, events.step, errors, recover)
            self.log_scalars(removal_scalars(decision, errors, self.poses), events.step)
        if self.depth_search is not None and self.depth_search_state is not None and events.depth_search:
            result = self.depth_search.step_post_backward(self.poses, self.depth_search_state, events.step,
                                                          lambda kept: self.check_render(kept, events.step))
            self.log_scalars(result.scalars(), events.step)

    def _compose_active(self) -> ComposedScene:
        """G_multi of all active instances, without dropout."""
        return self.compose(torch.nonzero(self.poses.active, as_tuple=False).squeeze(1), dropout=False)

    def reinitialise(self) -> None:
        """The schedule's ``reinitialise`` event: re-carve the geometry, then re-paint the albedo."""
        if self.hull is not None:
            self.hull.build(self.surfels, self.poses, self.optimizer_torch())
            self.extent = self.surfels.radius()
        if self.painter is not None:
            self.painter.paint(self.surfels, self.poses)

    def log_scalars(self, values: dict[str, float], step: int) -> None:
        """Write ``values`` to the run's logger at ``step`` (nothing outside a Trainer)."""
        if values and self.logger is not None:
            self.logger.log_metrics(values, step=step)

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
        # fused: one vectorised pass per parameter, element by element (so its result does not
        # depend on threads); equal to the loop implementation to rounding (tested), 2.5x faster
        # on the 1.5 M parameters, most of them the light's.
        return torch.optim.Adam(self.parameter_groups(), eps=1e-15, fused=True)

    def apply_learning_rates(self, phase: Phase) -> None:
        """Every parameter group's learning rate for the step of ``phase`` (:meth:`Schedule.learning_rate`)."""
        for group in self.optimizer_torch().param_groups:
            group.setdefault("initial_lr", group["lr"])
            group["lr"] = self.schedule.learning_rate(group["name"], phase, group["initial_lr"], self.extent)

    def optimizer_torch(self) -> torch.optim.Optimizer:
        """The torch optimizer itself (Lightning wraps it)."""
        optimizer = self.optimizers()
        return getattr(optimizer, "optimizer", optimizer)

    def on_train_start(self) -> None:
        # After a checkpoint's optimizer state is restored: moments in the parameters' layouts.
        optim_ops.match_state_layouts(self.optimizer_torch())

    # --------------------------------------------------------------------------- checkpoint
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Plain tensors and numbers: checkpoints are loaded with torch.load(weights_only=True).
        checkpoint["moomins"] = {
            "dropout_generator": self._dropout_generator.get_state(),
            "density": None if self.density_state is None else self.density_state.to_dict(),
            "removal": None if self.removal_state is None else self.removal_state.to_dict(),
            "depth_search": None if self.depth_search_state is None else self.depth_search_state.to_dict(),
            "extent": float(self.extent),  # the hull re-initialiser changes it
            "nonfinite_steps": int(self.nonfinite_steps), "nonfinite_in_a_row": int(self.nonfinite_in_a_row),
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        saved = checkpoint.get("moomins") or {}
        if saved.get("dropout_generator") is not None:
            self._dropout_generator.set_state(saved["dropout_generator"])
        if saved.get("density") is not None and self.density is not None:
            self.density_state = DensityState.from_dict(saved["density"])
        if saved.get("removal") is not None and self.removal is not None:
            self.removal_state = RemovalState.from_dict(saved["removal"])
        if saved.get("depth_search") is not None and self.depth_search is not None:
            self.depth_search_state = DepthSearchState.from_dict(saved["depth_search"])
        if saved.get("extent") is not None:
            self.extent = float(saved["extent"])
        self.nonfinite_steps = int(saved.get("nonfinite_steps", 0))
        self.nonfinite_in_a_row = int(saved.get("nonfinite_in_a_row", 0))
