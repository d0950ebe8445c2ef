"""The mesh of the current canonical object and its Chamfer distance, for the evaluation callback.

``MeshEvaluator(system, stage, alignment)`` is the ``mesh_evaluator`` of
``moomins.callbacks.evaluation.EvaluationCallback`` (called at "init" and "final"; settings:
``callbacks.mesh_eval``, :class:`~moomins.configs.callbacks.MeshEvalConfig`):

* it extracts the mesh of the canonical surfels (``moomins.eval.mesh.extract_mesh``, with the
  run's own rasterizer backend) and writes ``mesh.ply`` at "final", ``mesh_init.ply`` at "init"
  (object frame, run units);
* where the scene has a GT mesh it computes d_c in GT units (``moomins.eval.chamfer``): the
  estimated object frame differs from the GT object frame by a similarity. The pose evaluation
  aligns camera-in-object positions, p_gt ~ s R p_est + t, i.e. its Sim(3) ``alignment`` maps
  points of the ESTIMATED object frame into the GT object frame; applied to the estimated mesh's
  vertices it is exactly the start that ``chamfer_distance(init_sim3=...)`` expects
  (x_gt = s R x_est + t), then refined by similarity ICP. The alignment's translation holds the
  instances' rotation errors times their camera distance, so the same rotation and scale with
  the meshes' centroids matched is tried too, and ICP refines whichever places the mesh nearer
  the GT surface (:func:`moomins.eval.chamfer.best_start`). Without an alignment (no GT poses)
  ICP starts from matching centroids and RMS radii. An ICP whose scale runs away (outside
  x0.5–x2 of the start: it can shrink the estimate onto a patch of the GT surface) is rejected
  and d_c is measured at the start instead, with a warning.
* at "init" the surfels are made opaque before extraction (``opaque_init``): they start nearly
  transparent (opacity 0.1), so alpha >= 0.5 is reached almost nowhere and the mesh of the
  initialisation would be scraps instead of the sphere / SfM geometry it stands for.

Returns a :class:`MeshMeasurement` (d_c None where not computed), or None at a stage that is
not configured.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from moomins.configs.callbacks import MeshEvalConfig
from moomins.eval.mesh import extract_mesh, write_mesh
from moomins.run_folder import atomic_write

if TYPE_CHECKING:
    from moomins.models.system import MooMInsSystem

log = logging.getLogger("moomins")

MESH_FILES = {"final": "mesh.ply", "init": "mesh_init.ply"}


@dataclass
class MeshMeasurement:
    """The mesh of one stage and, where the scene has a GT mesh, its Chamfer distance (GT units)."""

    vertices: int
    faces: int
    seconds: float
    chamfer: Optional[float] = None  # d_c
    chamfer_est_to_gt: Optional[float] = None
    chamfer_gt_to_est: Optional[float] = None

    def scalars(self, stage: str) -> dict[str, float]:
        """``mesh_<stage>/<name>`` values (those computed), for the run's logger."""
        values = {"chamfer": self.chamfer, "chamfer_est_to_gt": self.chamfer_est_to_gt,
                  "chamfer_gt_to_est": self.chamfer_gt_to_est, "vertices": self.vertices, "faces": self.faces,
                  "seconds": self.seconds}
        return {f"mesh_{stage}/{key}": float(value) for key, value in values.items() if value is not None}


class MeshEvaluator:
    """Callable ``(system, stage, alignment) -> MeshMeasurement | None`` (see the module docstring).

    Args:
        out_dir: the run directory (meshes are written there).
        gt_mesh: the GT ``trimesh.Trimesh`` in the GT object frame, GT units, or None.
        config: ``callbacks.mesh_eval``: the stages that extract a mesh at all, the extraction
            settings, whether ICP refines the pose alignment before d_c (an ICP whose scale left
            ``icp_scale_range`` around the starting scale is rejected), and whether the "init"
            mesh is of the surfels made opaque.
    """

    def __init__(self, out_dir: Path | str, gt_mesh: Any, config: MeshEvalConfig) -> None:
        self.out_dir = Path(out_dir)
        self.gt_mesh = gt_mesh
        self.config = config
        self.meshes: dict[str, Any] = {}  # stage -> trimesh.Trimesh (for logging)

    def __call__(self, system: "MooMInsSystem", stage: str,
                 alignment: Optional[tuple] = None) -> Optional[MeshMeasurement]:
        if stage not in self.config.stages:
            return None
        started = time.perf_counter()
        surf = system.surfels.activated()
        opacities = surf.opacities
        if stage == "init" and self.config.opaque_init:
            # The initial surfels are nearly transparent (2DGS starts at opacity 0.1), so almost no
            # pixel reaches alpha 0.5 and the standard extraction returns scraps; the geometry the
            # initialisation stands for (the paper's "Init" d_c: the sphere, or the SfM surfels)
            # is that of its surfels made opaque.
            opacities = opacities.detach().clamp_min(0.99)
        result = extract_mesh(surf.means, surf.quats, surf.scales, opacities, system.rasterize, self.config.mesh)
        mesh = result.mesh
        self.meshes[stage] = mesh
        name = MESH_FILES.get(stage, f"mesh_{stage}.ply")
        if len(mesh.faces) > 0:
            atomic_write(self.out_dir / name, lambda tmp: write_mesh(mesh, tmp))
        else:
            log.warning("mesh extraction at %s gave no surface; %s not written", stage, name)
        out = MeshMeasurement(vertices=int(len(mesh.vertices)), faces=int(len(mesh.faces)), seconds=0.0)
        if self.gt_mesh is not None and len(mesh.faces) > 0:
            chamfer = self._chamfer(mesh, alignment, stage)
            out.chamfer, out.chamfer_est_to_gt = chamfer.d_c, chamfer.est_to_gt
            out.chamfer_gt_to_est = chamfer.gt_to_est
        out.seconds = time.perf_counter() - started
        log.info("mesh at %s: %d vertices, %d faces%s (%.1f s)", stage, out.vertices, out.faces,
                 f", d_c {out.chamfer:.4g}" if out.chamfer is not None else "", out.seconds)
        return out

    def _chamfer(self, mesh: Any, alignment: Optional[tuple], stage: str) -> Any:
        """d_c from the pose alignment (or the moment start), ICP-refined where that is sane."""
        from moomins.eval.chamfer import best_start, centroid_start, chamfer_distance, moment_init

        if alignment is None:
            start = moment_init(mesh, self.gt_mesh)
        else:
            # the pose alignment's origin is only as good as the rotations times the camera distance
            centred = centroid_start(mesh, self.gt_mesh, alignment)
            chosen, errors = best_start(mesh, self.gt_mesh, [alignment, centred])
            start = (alignment, centred)[chosen]
            if chosen == 1:
                log.info("mesh at %s: registered from the pose alignment's rotation and scale with the centroids "
                         "matched (%.3g from the GT surface; the pose alignment's own translation, %.3g away: "
                         "%.3g)", stage, errors[1], float(np.linalg.norm(centred[2] - alignment[2])), errors[0])
        if not self.config.icp:
            return chamfer_distance(mesh, self.gt_mesh, init_sim3=start, icp=False)
        refined = chamfer_distance(mesh, self.gt_mesh, init_sim3=start, icp=True)
        ratio = float(refined.sim3[0]) / float(start[0]) if float(start[0]) != 0 else float("nan")
        low, high = (float(v) for v in self.config.icp_scale_range)
        if not (low <= ratio <= high):
            # A similarity ICP can shrink the estimate onto a patch of the GT surface (one-sided
            # distance -> 0); such a "registration" would report a meaningless d_c.
            log.warning("mesh at %s: ICP changed the scale by x%.3g (outside [%g, %g]); d_c is measured "
                        "at the pose alignment without ICP", stage, ratio, low, high)
            return chamfer_distance(mesh, self.gt_mesh, init_sim3=start, icp=False)
        return refined


__all__ = ["MeshEvaluator", "MeshMeasurement", "MESH_FILES"]
