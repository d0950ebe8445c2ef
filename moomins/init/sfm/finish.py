"""The common ending of both SfM initialisers: from a reconstruction to an :class:`Initialisation`.

The registered instances' poses are moved to the object frame centred on the cloud
(:func:`moomins.init.sfm.depth_flip.robust_centre`), every instance SfM left out gets a
flagged best guess (:mod:`.unregistered`), an optional metric prior scales the result
(:mod:`.metric_scale`), and the geometry is the coloured cloud or, when it has fewer than
``min_points`` points, a sphere of the instances' apparent size. The report gets what was
registered and how, and with ground truth the errors of the initial poses (:mod:`.report`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from moomins.errors import MoominsError
from moomins.init.base import Initialisation
from moomins.init.sfm.config import SfmBaseOptions
from moomins.init.sfm.depth_flip import robust_centre
from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.metric_scale import metric_scale
from moomins.init.sfm.reconstruction import SfMModel, project
from moomins.init.sfm.report import evaluate_against_gt, record_time
from moomins.init.sfm.unregistered import guess_poses, mask_geometry, recentre
from moomins.scene import MultiInstanceScene


def point_colours(model: SfMModel, image: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P, C) mean image colour at every point's projections into its observing instances."""
    H, W, C = image.shape
    total = np.zeros((model.num_points, C))
    count = np.zeros(model.num_points)
    for j in np.unique(model.obs_instance):
        sel = model.obs_instance == j
        p = model.obs_point[sel]
        uv, z = project(K, model.R[j], model.t[j], model.points[p])
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
        ok = z > 0
        np.add.at(total, p[ok], image[v[ok], u[ok]])
        np.add.at(count, p[ok], 1)
    return (total / np.maximum(count, 1)[:, None]).clip(0, 1)


@dataclass
class _Registered:
    """The registered instances in the centred object frame: poses by instance, points,
    their colours and how each instance was registered."""

    R: dict[int, np.ndarray]
    t: dict[int, np.ndarray]
    points: np.ndarray
    colours: np.ndarray | None
    flags: dict[int, str]


def _registered(scene: MultiInstanceScene, model: SfMModel | None) -> _Registered:
    if model is None or not len(model.R):
        return _Registered({}, {}, np.zeros((0, 3)), None, {})
    centre = robust_centre(model.points) if model.num_points else np.zeros(3)
    t_reg, points = recentre(model.R, model.t, model.points, centre)
    colours = point_colours(model, scene.image, scene.K) if model.num_points else None
    return _Registered(dict(model.R), t_reg, points, colours, dict(model.flags))


def _all_poses(scene: MultiInstanceScene, registered: _Registered, features: list[InstanceFeatures] | None,
               matches: dict[tuple[int, int], np.ndarray]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(J,3,3), (J,3) poses of every instance in mask order and how each was found."""
    J = scene.J
    R_reg, t_reg = registered.R, registered.t
    missing = [j for j in range(J) if j not in R_reg]
    guesses = guess_poses(missing, R_reg, t_reg, scene.K, scene.visible_masks, features or [],
                          matches if features is not None else {})
    R = np.zeros((J, 3, 3))
    t = np.zeros((J, 3))
    status = []
    for j in range(J):
        if j in R_reg:
            R[j], t[j] = R_reg[j], t_reg[j]
            status.append(registered.flags.get(j, "colmap"))
        else:
            R[j], t[j], how = guesses[j]
            status.append(f"guess ({how})")
    return R, t, status


def _geometry(scene: MultiInstanceScene, points: np.ndarray, colours: np.ndarray | None,
              t: np.ndarray, min_points: int) -> dict[str, Any]:
    """The Initialisation's geometry fields: the cloud, or a sphere when it is too sparse."""
    _, areas = mask_geometry(scene.visible_masks)
    if len(points) >= min_points:
        return {"geometry": "points", "points": points, "colours": colours}
    # Sphere of the object's apparent size at the median depth, over the instances in front of the
    # camera: a model that left some behind it (an unresolved flip) gave a negative radius here.
    front = t[:, 2] > 0
    if not front.any():
        raise MoominsError(f"init=sfm placed every instance of {scene.source} behind the camera; try another "
                           "seed or more init.mapper_runs")
    radius = float(np.median(np.sqrt(areas[front] / np.pi) * t[front, 2] / scene.K[0, 0]))
    return {"geometry": "sphere", "radius": radius, "center": np.zeros(3)}


def finish_initialisation(scene: MultiInstanceScene, model: SfMModel | None,
                          features: list[InstanceFeatures] | None, matches: dict[tuple[int, int], np.ndarray],
                          options: SfmBaseOptions, report: dict[str, Any]) -> Initialisation:
    """Recentre, guess the missing instances, scale, choose the geometry, fill the report.

    features None (``sfm_plain``: COLMAP extracted its own) means no matches to guess from."""
    J = scene.J
    started = time.time()
    registered = _registered(scene, model)
    R_reg, t_reg = registered.R, registered.t
    R, t, status = _all_poses(scene, registered, features, matches)

    factor, scale_report = metric_scale(options.metric_scale,
                                        np.array([R_reg[j] for j in sorted(R_reg)]).reshape(-1, 3, 3),
                                        np.array([t_reg[j] for j in sorted(t_reg)]).reshape(-1, 3),
                                        registered.points, np.zeros(3))
    t = t * factor
    points = registered.points * factor
    geometry = _geometry(scene, points, registered.colours, t, options.min_points)

    report.update({
        "name": options.name, "instances": J, "registered": len(R_reg),
        "status": [{"mask_id": int(scene.instance_ids[j]), "how": status[j]} for j in range(J)],
        "flagged": [int(scene.instance_ids[j]) for j in range(J) if status[j].startswith("guess")],
        "points": int(len(points)), "geometry": geometry["geometry"], "scale": scale_report,
    })
    record_time(report, "finish", started)
    if scene.gt_R is not None:
        report["gt"] = evaluate_against_gt(R, t, scene, registered=[j in R_reg for j in range(J)])
    return Initialisation(R=R, t=t, units=scale_report["units"], report=report, **geometry)
