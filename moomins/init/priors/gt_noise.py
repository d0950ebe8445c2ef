"""``init=gt_noise``: ground-truth poses perturbed by exact amounts, sphere geometry.

The paper's protocol for XYZ1-5 and its convergence study (Sec. 5.3-5.4): every instance's
rotation is perturbed by EXACTLY ``rot_deg`` degrees about a uniformly random axis, and its
translation by EXACTLY ``trans`` scene units in a uniformly random direction; the geometry is
a sphere of ``radius`` about the object origin: a number, ``diameter`` (half the GT model's
diameter) or ``silhouette`` (the default: the sphere whose images match the instances' mask
areas at their initial depths, see ``silhouette_radius``), times ``radius_scale``. The keys and
their defaults: :class:`GtNoiseOptions`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Union

import numpy as np
import torch

from moomins.datamodules.readers.options import to_schema
from moomins.errors import ConfigError
from moomins.geometry import random_rotations_exact_angle, random_unit_vectors
from moomins.init.base import Initialisation
from moomins.registry import INITIALISERS
from moomins.scene import MultiInstanceScene


@dataclass
class GtNoiseOptions:
    """``init=gt_noise``; the paper's XYZ protocol is 5 deg / 30 mm."""

    name: str = "gt_noise"
    rot_deg: float = 5.0  # exact rotation noise (degrees, about a uniformly random axis)
    trans: float = 30.0  # exact translation noise (scene units, in a uniformly random direction)
    trans_rel: Optional[float] = None  # if set: trans = trans_rel x the median camera distance
    radius: Union[int, float, str] = "silhouette"  # sphere radius: a number | diameter | silhouette
    # x the radius above. A low-opacity sphere a little inside the silhouette places the painted
    # texture nearer the object's faces (they lie inside the silhouette's disc). Measured with
    # model=staged, 5 deg / 30 mm: the demo scene (development) 1.83 deg at 0.85 vs 2.50 at 1.0
    # after 600 steps; a 40-dice 640x480 scene (other print, light, distance) 1.27 vs 4.18 deg
    # after 1200 steps (at 1.0 the poses reach 3.3 deg, then drift once the shape is released).
    radius_scale: float = 0.85
    # wrong initial poses on purpose (a test of robust removal and the pose recovery): this many
    # instances, drawn with the seed, get their rotation turned by a further outlier_deg degrees
    outliers: int = 0
    outlier_deg: float = 120.0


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


def _sphere_radius(scene: MultiInstanceScene, t: np.ndarray, options: GtNoiseOptions) -> float:
    """The sphere's radius for the initial translations ``t`` (J,3): ``radius`` x ``radius_scale``."""
    radius = options.radius
    if radius == "silhouette":
        radius = silhouette_radius(scene, t)
    elif radius == "diameter":
        radius = _model_radius(scene)
    elif not isinstance(radius, (int, float)) or float(radius) <= 0:
        raise ConfigError(f"init.radius must be a positive number, diameter or silhouette; got {radius!r}")
    if not options.radius_scale > 0:
        raise ConfigError(f"init.radius_scale must be > 0, got {options.radius_scale}")
    return float(radius) * options.radius_scale


@INITIALISERS.register("gt_noise")
def gt_noise_initialisation(scene: MultiInstanceScene, cfg: Mapping[str, Any] | None,
                            seed: int = 0) -> Initialisation:
    """Noisy ground truth + sphere (see the module docstring). Needs GT poses in the scene."""
    options = to_schema(cfg, GtNoiseOptions, "init")
    if scene.gt_R is None or scene.gt_t is None:
        raise ConfigError(
            f"init=gt_noise needs ground-truth poses, and {scene.source} has none; use init=sfm"
        )
    trans = options.trans
    if options.trans_rel is not None:
        # A fraction of the camera distance (the demo's "5 % of the camera distance").
        trans = options.trans_rel * float(np.median(scene.gt_t[:, 2]))
    if trans < 0 or options.rot_deg < 0:
        raise ConfigError(f"init.rot_deg and init.trans must be >= 0, got {options.rot_deg}, {trans}")
    R, t = perturb_poses(np.asarray(scene.gt_R, float), np.asarray(scene.gt_t, float),
                         options.rot_deg, trans, seed)
    outliers = turn_outliers(R, options.outliers, options.outlier_deg, seed)
    radius = _sphere_radius(scene, t, options)
    return Initialisation(
        R=R, t=t, geometry="sphere", radius=radius, center=np.zeros(3), units=scene.units,
        report={"name": "gt_noise", "rot_deg": options.rot_deg, "trans": float(trans), "radius": radius,
                "outliers": outliers},
    )


def turn_outliers(R: np.ndarray, count: int, degrees: float, seed: int) -> list[int]:
    """Turn ``count`` instances of R (J,3,3), drawn with ``seed``, by exactly ``degrees`` more (in place,
    random axes); returns their indices."""
    if not 0 <= int(count) <= R.shape[0]:
        raise ConfigError(f"init.outliers must be between 0 and the {R.shape[0]} instances, got {count}")
    if int(count) == 0:
        return []
    generator = torch.Generator().manual_seed(int(seed) + 101)
    chosen = torch.randperm(R.shape[0], generator=generator)[: int(count)].sort().values
    turns = random_rotations_exact_angle(int(count), float(degrees), generator=generator).double().numpy()
    R[chosen.numpy()] = turns @ R[chosen.numpy()]
    return chosen.tolist()
