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
    """Replaces the canonical surfels by ``config.count`` surfels on the visual hull of the amodal masks.

    The carving box is centred on the surfels and holds them (1.3 x their spread), and never smaller
    than twice the object radius that the masks give (each mask's equivalent-disc radius at its
    instance's depth, the median): by the time the hull is carved the surfels may have shrunk or
    collapsed (measured: a joint-schedule run on the demo kept surfels of zero spread, and 2000 surfels
    on a one-vertex hull gave non-finite losses from the next step on). A hull that cannot be carved
    (empty, or fewer than 4 vertices) leaves the surfels as they are, with a warning.
    """

    def __init__(self, scene: MultiInstanceScene, config: SurfelConfig, seed: int) -> None:
        self.masks = torch.from_numpy(scene.amodal_masks)
        self.K = torch.as_tensor(scene.K).float()
        self.config = config
        self.seed = int(seed)

    def object_radius(self, t: torch.Tensor, active: torch.Tensor) -> float:
        """The median over the active instances of sqrt(mask area / pi) x depth / focal length."""
        area = self.masks[active].flatten(1).sum(1).double()
        focal = 0.5 * float(self.K[0, 0] + self.K[1, 1])
        radii = torch.sqrt(area / torch.pi) * t[active, 2].double().abs() / focal
        return float(radii[area > 0].median()) if bool((area > 0).any()) else 0.0

    def build(self, surfels: CanonicalSurfels, poses: InstancePoses, optimizer: torch.optim.Optimizer) -> bool:
        """Carve the hull through the current poses of the active instances and swap in its surfels
        (their Adam moments restart at zero); False (surfels unchanged) where no hull can be carved."""
        cfg = self.config
        with torch.no_grad():
            R, t = poses.matrices()
            active = poses.active.cpu()
            R, t = R.cpu(), t.cpu()
            means = surfels.params["means"].detach().cpu()
            finite = torch.isfinite(means).all(dim=-1)
            center = means[finite].mean(0) if bool(finite.any()) else torch.zeros(3)
            spread = float((means[finite] - center).norm(dim=-1).max()) if bool(finite.any()) else 0.0
            half = max(1.3 * spread, 2.0 * self.object_radius(t, active))
            if not half > 0.0:
                log.warning("visual hull not carved: neither the surfels nor the masks give the object a size; "
                            "the surfels stay as they are")
                return False
            try:
                hull = carve_visual_hull(R[active], t[active], self.K, self.masks[active], center, half,
                                         resolution=int(cfg.hull_resolution), min_fraction=float(cfg.hull_min_fraction))
            except ValueError as error:  # empty: the masks and the poses do not agree
                log.warning("visual hull not carved (%s); the surfels stay as they are", error)
                return False
            if len(hull.mesh.vertices) < 4 or not float(hull.mesh.area) > 0.0:
                log.warning("visual hull not carved: %d vertices; the surfels stay as they are", len(hull.mesh.vertices))
                return False
            points, normals = surfels_on_mesh(hull.mesh, int(cfg.count), self.seed)
            fresh = point_cloud_surfels(points, None, channels=surfels.channels, opacity=float(cfg.hull_opacity),
                                        roughness=float(cfg.roughness), seed=self.seed)
            tensors = {k: v.detach().clone() for k, v in fresh.params.items()}
            tensors["quats"] = frames_with_normal(torch.as_tensor(normals, dtype=torch.float32))
            replace_all(surfels, optimizer, tensors)
        log.info("geometry carved from %d silhouettes: %d surfels on a hull of %d vertices (voxel %.3g)",
                 hull.views, surfels.n, len(hull.mesh.vertices), hull.voxel_size)
        return True


__all__ = ["AlbedoPainter", "HullBuilder"]
