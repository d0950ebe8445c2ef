"""The mesh of the current canonical object and its Chamfer distance, for the evaluation callback.

``MeshEvaluator(system, stage, alignment)`` is the ``mesh_evaluator`` of
``moomins.callbacks.evaluation.EvaluationCallback`` (called at "init" and "final"):

* it extracts the mesh of the canonical surfels (``moomins.eval.mesh.extract_mesh``, with the
  run's own rasterizer backend) and writes ``mesh.ply`` at "final", ``mesh_init.ply`` at "init"
  (object frame, run units);
* where the scene has a GT mesh it computes d_c in GT units (``moomins.eval.chamfer``): the
  estimated object frame differs from the GT object frame by a similarity. The pose evaluation
  aligns camera-in-object positions, p_gt ~ s R p_est + t, i.e. its Sim(3) ``alignment`` maps
  points of the ESTIMATED object frame into the GT object frame; applied to the estimated mesh's
  vertices it is exactly the start that ``chamfer_distance(init_sim3=...)`` expects
  (x_gt = s R x_est + t), then refined by similarity ICP. Without an alignment (no GT poses)
  ICP starts from matching centroids and RMS radii. An ICP whose scale runs away (outside
  x0.5–x2 of the start: it can shrink the estimate onto a patch of the GT surface) is rejected
  and d_c is measured at the start instead, with a warning.
* at "init" the surfels are made opaque before extraction (``opaque_init``): they start nearly
  transparent (opacity 0.1), so alpha >= 0.5 is reached almost nowhere and the mesh of the
  initialisation would be scraps instead of the sphere / SfM geometry it stands for.

Returns {"chamfer", "chamfer_est_to_gt", "chamfer_gt_to_est"} (None where not computed) plus
"mesh_vertices", "mesh_faces" and "mesh_seconds".
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Optional, Sequence

from moomins.eval.mesh import MeshOptions, extract_mesh, write_mesh

log = logging.getLogger("moomins")

MESH_FILES = {"final": "mesh.ply", "init": "mesh_init.ply"}


class MeshEvaluator:
    """Callable ``(system, stage, alignment) -> dict`` (see the module docstring).

    Args:
        out_dir: the run directory (meshes are written there).
        gt_mesh: the GT ``trimesh.Trimesh`` in the GT object frame, GT units, or None.
        options: mesh extraction settings.
        stages: the stages that extract a mesh at all (others return nothing).
        icp: refine the pose alignment by similarity ICP before measuring d_c.
        opaque_init: at "init", extract the mesh of the surfels made opaque (see below).
        icp_scale_range: an ICP result whose scale left this factor range around the starting
            scale is rejected (d_c is then measured at the start, with a warning).
    """

    def __init__(self, out_dir: Path | str, gt_mesh: Any = None, options: Optional[MeshOptions] = None,
                 stages: Sequence[str] = ("init", "final"), icp: bool = True, opaque_init: bool = True,
                 icp_scale_range: tuple[float, float] = (0.5, 2.0)) -> None:
        self.out_dir = Path(out_dir)
        self.gt_mesh = gt_mesh
        self.options = options or MeshOptions()
        self.stages = tuple(stages)
        self.icp = bool(icp)
        self.opaque_init = bool(opaque_init)
        self.icp_scale_range = (float(icp_scale_range[0]), float(icp_scale_range[1]))
        self.meshes: dict[str, Any] = {}  # stage -> trimesh.Trimesh (for logging)

    def __call__(self, system: Any, stage: str, alignment: Optional[tuple] = None) -> dict[str, Any]:
        empty = {"chamfer": None, "chamfer_est_to_gt": None, "chamfer_gt_to_est": None}
        if stage not in self.stages:
            return {}
        started = time.perf_counter()
        surf = system.surfels.activated()
        opacities = surf.opacities
        if stage == "init" and self.opaque_init:
            # The initial surfels are nearly transparent (2DGS starts at opacity 0.1), so almost no
            # pixel reaches alpha 0.5 and the standard extraction returns scraps; the geometry the
            # initialisation stands for (the paper's "Init" d_c: the sphere, or the SfM surfels)
            # is that of its surfels made opaque.
            opacities = opacities.detach().clamp_min(0.99)
        rasterizer = getattr(system, "rasterize", None) or getattr(system, "rasterizer_name", "auto")
        result = extract_mesh(surf.means, surf.quats, surf.scales, opacities, rasterizer, self.options)
        mesh = result.mesh
        self.meshes[stage] = mesh
        name = MESH_FILES.get(stage, f"mesh_{stage}.ply")
        if len(mesh.faces) > 0:
            write_mesh(mesh, self.out_dir / name)
        else:
            log.warning("mesh extraction at %s gave no surface; %s not written", stage, name)
        out: dict[str, Any] = dict(empty, mesh_vertices=int(len(mesh.vertices)), mesh_faces=int(len(mesh.faces)))
        if self.gt_mesh is not None and len(mesh.faces) > 0:
            chamfer = self._chamfer(mesh, alignment, stage)
            out.update(chamfer=chamfer.d_c, chamfer_est_to_gt=chamfer.est_to_gt,
                       chamfer_gt_to_est=chamfer.gt_to_est)
        out["mesh_seconds"] = time.perf_counter() - started
        _log_scalars(system, stage, out)
        log.info("mesh at %s: %d vertices, %d faces%s (%.1f s)", stage, out["mesh_vertices"], out["mesh_faces"],
                 f", d_c {out['chamfer']:.4g}" if out["chamfer"] is not None else "", out["mesh_seconds"])
        return out


    def _chamfer(self, mesh: Any, alignment: Optional[tuple], stage: str) -> Any:
        """d_c from the pose alignment (or the moment start), ICP-refined where that is sane."""
        from moomins.eval.chamfer import chamfer_distance, moment_init

        start = alignment if alignment is not None else moment_init(mesh, self.gt_mesh)
        if not self.icp:
            return chamfer_distance(mesh, self.gt_mesh, init_sim3=start, icp=False)
        refined = chamfer_distance(mesh, self.gt_mesh, init_sim3=start, icp=True)
        ratio = float(refined.sim3[0]) / float(start[0]) if float(start[0]) != 0 else float("nan")
        low, high = self.icp_scale_range
        if not (low <= ratio <= high):
            # A similarity ICP can shrink the estimate onto a patch of the GT surface (one-sided
            # distance -> 0); such a "registration" would report a meaningless d_c.
            log.warning("mesh at %s: ICP changed the scale by x%.3g (outside [%g, %g]); d_c is measured "
                        "at the pose alignment without ICP", stage, ratio, low, high)
            return chamfer_distance(mesh, self.gt_mesh, init_sim3=start, icp=False)
        return refined


def _log_scalars(system: Any, stage: str, out: dict[str, Any]) -> None:
    """TensorBoard scalars mesh_<stage>/{vertices, faces, seconds, chamfer*} where a logger exists."""
    try:
        logger = system.logger
    except Exception:  # noqa: BLE001 - outside a Trainer
        logger = None
    if logger is None:
        return
    values = {f"mesh_{stage}/{key.replace('mesh_', '')}": float(value) for key, value in out.items()
              if value is not None}
    logger.log_metrics(values, step=int(getattr(system, "global_step", 0)))


def mesh_options(cfg: Any) -> MeshOptions:
    """:class:`MeshOptions` from the ``callbacks.mesh_eval.mesh`` mapping."""
    from moomins.errors import reject_unknown_keys

    values = dict(cfg or {})
    reject_unknown_keys("callbacks.mesh_eval.mesh", values, MeshOptions)
    return MeshOptions(**values)


__all__ = ["MeshEvaluator", "mesh_options", "MESH_FILES"]
