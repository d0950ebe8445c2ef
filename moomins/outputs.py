"""The files of a finished run (the README's "Outputs of a run"; poses and units: docs/conventions.md).

``poses.json``  per instance {"mask_id", "cam_R_m2c" (9, row-major), "cam_t_m2c" (3), "removed",
                "units" ("mm" | "sfm"), "scene_id", "im_id", "obj_id", "score"} in the run's units
                (BOP's T_c_o: object → camera); ``moomins.bop_export`` says what the score is.
``canonical.ply`` the canonical surfels in the 3DGS/2DGS PLY layout, so splat viewers open it:
                x y z, nx ny nz (surfel normal), f_dc_0..2 (albedo as the SH DC term, i.e.
                (albedo − 0.5)/C0; grey albedo is replicated), opacity (logit), scale_0..1 (log),
                rot_0..3 (wxyz), plus roughness (in [0,1]).
``metrics.json`` {"units", "init", "final", "instances", "steps", "seconds", ...}; a value not
                computed is null, never absent. Written LAST with "status": "finished".
``renders/``    render.png (all active instances, full shading), overlay.png (render over the
                photo), error.png (per-pixel |render − photo| inside the visible masks),
                target.png (the photo inside the masks).

Every file is written under a temporary name and renamed (:func:`moomins.run_folder.atomic_write`;
it lives there because the callbacks, which this module imports, write meshes with it too).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np
import torch
from plyfile import PlyData, PlyElement

from moomins.callbacks.evaluation import PoseMetrics, StageResult
from moomins.geometry import quaternion_to_matrix
from moomins.run_folder import atomic_write, write_json
from moomins.scene import MultiInstanceScene

SH_C0 = 0.28209479177387814


def _jsonable(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _finite_or_none(value: Any) -> Optional[float]:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def write_poses(path: Path, R: np.ndarray, t: np.ndarray, scene: MultiInstanceScene, removed: np.ndarray,
                scores: np.ndarray, units: str) -> None:
    """poses.json: per instance its pose T_c_o (R (J,3,3), t (J,3) in ``units``), its ids in the
    BOP sense, whether it was removed and its score (J,) (NaN: not computed → null)."""
    scene_id, im_id, obj_id = scene.bop_ids
    # poses are metric only when the initialisation was (GT, or SfM with a scale prior)
    units = "mm" if units == "mm" else "sfm"
    instances = [
        {"mask_id": int(scene.instance_ids[j]), "cam_R_m2c": [float(v) for v in R[j].reshape(-1)],
         "cam_t_m2c": [float(v) for v in t[j]], "removed": bool(removed[j]), "units": units,
         "scene_id": int(scene_id), "im_id": int(im_id), "obj_id": int(obj_id),
         "score": _finite_or_none(scores[j])}
        for j in range(len(R))
    ]
    write_json(path, instances, default=_jsonable)


def write_canonical_ply(path: Path, params: dict[str, torch.Tensor]) -> None:
    """The surfels in the 3DGS/2DGS PLY layout (see the module docstring)."""
    means = params["means"].detach().cpu().numpy()
    quats = params["quats"].detach().cpu()
    quats = (quats / quats.norm(dim=-1, keepdim=True)).numpy()
    normals = quaternion_to_matrix(torch.from_numpy(quats))[:, :, 2].numpy()
    albedo = params["albedo"].detach().cpu().numpy()
    if albedo.shape[1] == 1:
        albedo = np.repeat(albedo, 3, axis=1)
    f_dc = (albedo - 0.5) / SH_C0
    columns = {
        "x": means[:, 0], "y": means[:, 1], "z": means[:, 2],
        "nx": normals[:, 0], "ny": normals[:, 1], "nz": normals[:, 2],
        "f_dc_0": f_dc[:, 0], "f_dc_1": f_dc[:, 1], "f_dc_2": f_dc[:, 2],
        "opacity": params["opacity_logits"].detach().cpu().numpy(),
        "scale_0": params["log_scales"][:, 0].detach().cpu().numpy(),
        "scale_1": params["log_scales"][:, 1].detach().cpu().numpy(),
        "rot_0": quats[:, 0], "rot_1": quats[:, 1], "rot_2": quats[:, 2], "rot_3": quats[:, 3],
        "roughness": torch.sigmoid(params["roughness_logits"][:, 0]).detach().cpu().numpy(),
    }
    records = np.empty(len(means), dtype=[(name, "f4") for name in columns])
    for name, values in columns.items():
        records[name] = values
    ply = PlyData([PlyElement.describe(records, "vertex")])
    atomic_write(path, lambda tmp: ply.write(str(tmp)))


def _to_uint8(image: np.ndarray) -> np.ndarray:
    image = np.clip(image, 0.0, 1.0)
    if image.shape[-1] == 3:
        image = image[..., ::-1]  # OpenCV writes BGR
    return (image * 255.0 + 0.5).astype(np.uint8)


def write_renders(directory: Path, render: np.ndarray, alpha: np.ndarray, scene: MultiInstanceScene) -> None:
    """render (H,W,C) premultiplied over black, alpha (H,W,1), and the scene's photo."""
    directory.mkdir(parents=True, exist_ok=True)
    photo = scene.image
    visible = scene.visible_masks.any(0)[..., None] if scene.J else np.zeros(photo.shape[:2] + (1,), bool)
    overlay = render + (1.0 - alpha) * photo * 0.5
    error = np.abs(render - photo).mean(-1, keepdims=True) * visible
    error_vis = cv2.applyColorMap(_to_uint8(np.repeat(np.clip(error * 4, 0, 1), 3, -1))[..., 0], cv2.COLORMAP_INFERNO)
    images = {"render.png": _to_uint8(render), "overlay.png": _to_uint8(overlay),
              "target.png": _to_uint8(photo * visible), "error.png": error_vis}
    for name, image in images.items():
        atomic_write(directory / name, lambda tmp, image=image: cv2.imwrite(str(tmp), image))


def instance_records(mask_ids: np.ndarray, gt_index: Optional[np.ndarray], removed: np.ndarray,
                     final: Optional[PoseMetrics], removal_errors: Optional[np.ndarray] = None) -> list[dict]:
    """metrics.json's "instances": per instance its mask id, GT match, removal and final errors."""
    per_instance = final is not None and final.re_deg is not None and final.te is not None
    records = []
    for j in range(len(mask_ids)):
        records.append({
            "mask_id": int(mask_ids[j]),
            "gt_index": None if gt_index is None or gt_index[j] < 0 else int(gt_index[j]),
            "removed": bool(removed[j]),
            "re_deg": _finite_or_none(final.re_deg[j]) if per_instance else None,
            "te": _finite_or_none(final.te[j]) if per_instance else None,
            "removal_error": None if removal_errors is None else _finite_or_none(removal_errors[j]),
        })
    return records


def metrics_block(result: Optional[StageResult]) -> dict[str, Optional[float]]:
    """metrics.json's "init" / "final": MRE, MTE (evo's, and with the object's symmetries) and d_c (both
    directions), null where not computed."""
    values = result.scalars() if result is not None else {}
    keys = ("mre_deg", "mte", "mre_sym_deg", "mte_sym", "mte_obj", "chamfer", "chamfer_est_to_gt", "chamfer_gt_to_est")
    return {key: _finite_or_none(values.get(key)) for key in keys}


def write_metrics(path: Path, payload: dict[str, Any]) -> None:
    write_json(path, payload, default=_jsonable)
