"""Metric scale for a non-metric SfM initialisation, from one optional prior.

Structure from motion fixes the object and the virtual cameras up to a similarity; the
evaluation removes it with a Sim(3) alignment (as the paper does). With one prior the run
can be metric (mm):

- ``object_diameter`` (mm): the reconstructed cloud's diameter, measured as twice the 97th
  percentile of the points' distances to the object's centre (the cloud is noisy at its
  extremes; its largest pairwise distance would follow outliers), is scaled to the prior.
- ``plane_distance`` (mm): the distance from the camera to the support plane. The instances'
  centres lie near a plane parallel to the support; its normal n (pointing away from the
  camera) gives "down". Each instance's lowest point is the maximum of n·p over the cloud
  placed at its pose; the support plane n·p = h goes through the median of those, and h is
  scaled to the prior.

Exactly one prior may be given (:class:`MetricScaleOptions`); with none the poses stay in SfM
units and the evaluation aligns by Sim(3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from moomins.errors import ConfigError


@dataclass
class MetricScaleOptions:
    """``init.metric_scale``: one optional prior (mm); none: SfM units."""

    object_diameter: float | None = None
    plane_distance: float | None = None


def cloud_diameter(points: np.ndarray, centre: np.ndarray) -> float:
    """Twice the 97th percentile of the distances to ``centre``."""
    if len(points) < 3:
        raise ConfigError("init.metric_scale.object_diameter needs a point cloud; the SfM model has "
                          "fewer than 3 points")
    return 2.0 * float(np.percentile(np.linalg.norm(points - centre, axis=1), 97))


def support_plane(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, float]:
    """(n, h): unit normal pointing away from the camera and distance of the support plane.

    R (J,3,3), t (J,3): the registered instances' T_c_o; points (P,3): the cloud, object frame."""
    if len(t) < 3:
        raise ConfigError("init.metric_scale.plane_distance needs at least 3 registered instances")
    centred = t - t.mean(axis=0)
    _, _, Vt = np.linalg.svd(centred)
    n = Vt[-1]
    if n @ t.mean(axis=0) < 0:
        n = -n
    lowest = np.array([float(np.max((points @ Rj.T + tj) @ n)) for Rj, tj in zip(R, t)])
    return n, float(np.median(lowest))


def metric_scale(options: MetricScaleOptions, R: np.ndarray, t: np.ndarray, points: np.ndarray,
                 centre: np.ndarray) -> tuple[float, dict[str, Any]]:
    """(factor from SfM units to mm, report). Factor 1.0 and units "sfm" without a prior."""
    diameter, distance = options.object_diameter, options.plane_distance
    if diameter is not None and distance is not None:
        raise ConfigError("give one of init.metric_scale.object_diameter and "
                          "init.metric_scale.plane_distance, not both")
    if diameter is not None:
        if not float(diameter) > 0:
            raise ConfigError(f"init.metric_scale.object_diameter must be > 0 (mm), got {diameter}")
        measured = cloud_diameter(points, centre)
        return float(diameter) / measured, {"prior": "object_diameter", "value_mm": float(diameter),
                                             "measured_sfm": measured, "units": "mm"}
    if distance is not None:
        if not float(distance) > 0:
            raise ConfigError(f"init.metric_scale.plane_distance must be > 0 (mm), got {distance}")
        n, h = support_plane(R, t, points)
        if h <= 0:
            raise ConfigError("the fitted support plane is not in front of the camera; drop "
                              "init.metric_scale.plane_distance")
        return float(distance) / h, {"prior": "plane_distance", "value_mm": float(distance),
                                      "measured_sfm": h, "normal": n.tolist(), "units": "mm"}
    return 1.0, {"prior": None, "units": "sfm"}
