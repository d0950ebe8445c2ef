"""``init=gt_noise``: ground-truth poses perturbed by exact amounts, sphere geometry.

The paper's protocol for XYZ1-5 and its convergence study (Sec. 5.3-5.4): every instance's
rotation is perturbed by EXACTLY ``rot_deg`` degrees about a uniformly random axis, and its
translation by EXACTLY ``trans`` scene units in a uniformly random direction; the geometry is
a sphere of ``radius`` about the object origin: a number, ``diameter`` (half the GT model's
diameter; used when the key is absent) or ``silhouette`` (conf/init/gt_noise.yaml's default:
the sphere whose images match the instances' mask areas at their initial depths, see
``silhouette_radius``), times ``radius_scale``.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from moomins.errors import ConfigError
from moomins.geometry import random_rotations_exact_angle, random_unit_vectors
from moomins.init.base import Initialisation
from moomins.registry import INITIALISERS
from moomins.scene import MultiInstanceScene


def perturb_poses(
    R: np.ndarray, t: np.ndarray, rot_deg: float, trans: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """R' = ΔR_j R_j with angle(ΔR_j) = rot_deg exactly; t' = t_j + trans · u_j with |u_j| = 1."""
    generator = torch.Generator().manual_seed(int(seed))
    J = R.shape[0]
    delta = random_rotations_exact_angle(J, float(rot_deg), generator=generator).double().numpy()
    directions = random_unit_vectors(J, generator=generator).double().numpy()
    return delta @ R, t + float(trans) * directions


def _model_radius(scene: MultiInstanceScene) -> float:
    if getattr(scene, "diameter", None):
        return 0.5 * float(scene.diameter)
    if getattr(scene, "mesh", None) is not None:
        vertices = np.asarray(scene.mesh.vertices)
        return 0.5 * float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    raise ConfigError("init=gt_noise needs init.radius=... (the scene has no GT model to size the sphere)")


def silhouette_radius(scene: MultiInstanceScene, t: np.ndarray) -> float:
    """Radius r of the sphere whose images have the instances' mask areas: A_j = pi (f r / z_j)^2.

    Not in the paper, which gives no radius. Needs no model: half the diameter is only known
    with a GT model, and over-sizes the sphere for anything that is not itself a sphere (the
    demo's dice: 19.0 mm from the silhouettes vs 20.0 mm from the diameter).
    Uses the amodal masks of the instances that are (nearly) unoccluded, their depths z_j from
    the initial poses t (J,3) and f = sqrt(fx fy); with fewer than three such instances, the
    75th percentile over all (occlusion only ever shrinks a mask).
    """
    areas = scene.amodal_masks.reshape(scene.J, -1).sum(1).astype(np.float64)
    visible = scene.visible_masks.reshape(scene.J, -1).sum(1).astype(np.float64)
    focal = float(np.sqrt(scene.K[0, 0] * scene.K[1, 1]))
    radii = np.asarray(t, np.float64)[:, 2] * np.sqrt(areas / np.pi) / focal
    whole = visible >= 0.95 * areas
    if int(whole.sum()) >= 3:
        return float(np.median(radii[whole]))
    return float(np.percentile(radii, 75))


@INITIALISERS.register("gt_noise")
def gt_noise_initialisation(scene: MultiInstanceScene, cfg: Mapping[str, Any], seed: int = 0) -> Initialisation:
    """Noisy ground truth + sphere (see the module docstring). Needs GT poses in the scene."""
    if scene.gt_R is None or scene.gt_t is None:
        raise ConfigError(
            f"init=gt_noise needs ground-truth poses, and {scene.source} has none; use init=sfm"
        )
    trans = cfg.get("trans")
    if cfg.get("trans_rel") is not None:
        # A fraction of the camera distance (the demo's "5 % of the camera distance").
        trans = float(cfg["trans_rel"]) * float(np.median(scene.gt_t[:, 2]))
    if trans is None or float(trans) < 0 or float(cfg.get("rot_deg", 0)) < 0:
        raise ConfigError(f"init.rot_deg and init.trans must be >= 0, got {cfg.get('rot_deg')}, {trans}")
    R, t = perturb_poses(np.asarray(scene.gt_R, float), np.asarray(scene.gt_t, float),
                         float(cfg.get("rot_deg", 5.0)), float(trans), seed)
    radius = cfg.get("radius") or "diameter"
    if radius == "silhouette":
        radius = silhouette_radius(scene, t)
    elif radius == "diameter":
        radius = _model_radius(scene)
    elif not isinstance(radius, (int, float)) or float(radius) <= 0:
        raise ConfigError(f"init.radius must be a positive number, diameter or silhouette; got {radius!r}")
    scale = float(cfg.get("radius_scale", 1.0))
    if not scale > 0:
        raise ConfigError(f"init.radius_scale must be > 0, got {scale}")
    radius = float(radius) * scale
    return Initialisation(
        R=R, t=t, geometry="sphere", radius=float(radius), center=np.zeros(3), units=scene.units,
        report={"name": "gt_noise", "rot_deg": float(cfg.get("rot_deg", 5.0)), "trans": float(trans),
                "radius": float(radius)},
    )
