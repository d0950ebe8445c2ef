"""Re-initialisers: parts of the model derived again from the current poses when the coarse phase ends.

Not in the paper. The coarse phase (:mod:`moomins.schedule`) moves the instances; whatever was
derived from the initial poses is derived again from the corrected ones, on the schedule's
``reinitialise`` event (once, before the first step, when there is no translation-only phase):

* :class:`HullBuilder` — the canonical surfels replaced by surfels on the visual hull carved
  from the amodal masks through the current poses (``model.surfels.geometry=hull``);
* :class:`AlbedoPainter` — the albedo painted from the photo through the current poses
  (``model.surfels.albedo_init=project``; also once when the run starts).

Both change parameters only through :mod:`moomins.models.optim_ops`.
"""

from __future__ import annotations

import logging

import torch

from moomins.configs.model import SurfelConfig
from moomins.init.priors.visual_hull import carve_visual_hull, surfels_on_mesh
from moomins.models.initialisers import frames_with_normal, point_cloud_surfels, project_albedo
from moomins.models.optim_ops import replace_all
from moomins.models.poses import InstancePoses
from moomins.models.surfels import CanonicalSurfels
from moomins.scene import MultiInstanceScene

log = logging.getLogger("moomins")


class AlbedoPainter:
    """Paints the albedo from the scene's photo through the current poses (:func:`project_albedo`)."""

    def __init__(self, scene: MultiInstanceScene) -> None:
        self.image = torch.from_numpy(scene.image).float()
        self.masks = torch.from_numpy(scene.visible_masks)
        self.K = torch.as_tensor(scene.K).float()

    def paint(self, surfels: CanonicalSurfels, poses: InstancePoses) -> int:
        """Paint every surfel an active instance shows; returns how many received a colour."""
        with torch.no_grad():
            R, t = poses.matrices()
            active = poses.active
            count = project_albedo(surfels, R[active].cpu(), t[active].cpu(), self.K, self.image,
                                   self.masks[active.cpu()])
        log.info("albedo painted from the photo through the current poses: %d of %d surfels", count, surfels.n)
        return count


class HullBuilder:
    """Replaces the canonical surfels by ``config.count`` surfels on the visual hull of the amodal masks."""

    def __init__(self, scene: MultiInstanceScene, config: SurfelConfig, seed: int) -> None:
        self.masks = torch.from_numpy(scene.amodal_masks)
        self.K = torch.as_tensor(scene.K).float()
        self.config = config
        self.seed = int(seed)

    def build(self, surfels: CanonicalSurfels, poses: InstancePoses, optimizer: torch.optim.Optimizer) -> None:
        """Carve the hull through the current poses of the active instances and swap in its surfels
        (their Adam moments restart at zero)."""
        cfg = self.config
        with torch.no_grad():
            R, t = poses.matrices()
            active = poses.active.cpu()
            means = surfels.params["means"].detach().cpu()
            center = means.mean(0)
            half = 1.3 * float((means - center).norm(dim=-1).max())
            hull = carve_visual_hull(R[active].cpu(), t[active].cpu(), self.K, self.masks[active], center, half,
                                     resolution=int(cfg.hull_resolution), min_fraction=float(cfg.hull_min_fraction))
            points, normals = surfels_on_mesh(hull.mesh, int(cfg.count), self.seed)
            fresh = point_cloud_surfels(points, None, channels=surfels.channels, opacity=float(cfg.hull_opacity),
                                        roughness=float(cfg.roughness), seed=self.seed)
            tensors = {k: v.detach().clone() for k, v in fresh.params.items()}
            tensors["quats"] = frames_with_normal(torch.as_tensor(normals, dtype=torch.float32))
            replace_all(surfels, optimizer, tensors)
        log.info("geometry carved from %d silhouettes: %d surfels on a hull of %d vertices (voxel %.3g)",
                 hull.views, surfels.n, len(hull.mesh.vertices), hull.voxel_size)


__all__ = ["AlbedoPainter", "HullBuilder"]
