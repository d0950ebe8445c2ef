"""The metric scale priors (moomins.init.sfm.metric_scale)."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.errors import ConfigError
from moomins.init.sfm.metric_scale import MetricScaleOptions, cloud_diameter, metric_scale, support_plane
from moomins.init.sfm.unregistered import rotation_about_optical_axis


def test_metric_scale_from_the_object_diameter_and_the_support_plane() -> None:
    rng = np.random.default_rng(2)
    points = rng.normal(size=(2000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    assert abs(cloud_diameter(points, np.zeros(3)) - 2.0) < 0.01
    J = 10
    R = np.stack([rotation_about_optical_axis(a) for a in rng.uniform(0, 6, J)])
    t = np.c_[rng.uniform(-5, 5, (J, 2)), np.full(J, 30.0)]
    n, h = support_plane(R, t, points)
    assert abs(abs(n[2]) - 1) < 1e-9 and n[2] > 0 and abs(h - 31.0) < 0.01
    factor, report = metric_scale(MetricScaleOptions(plane_distance=620.0), R, t, points, np.zeros(3))
    assert abs(factor - 20.0) < 0.01 and report["units"] == "mm"
    factor, report = metric_scale(MetricScaleOptions(object_diameter=40.0), R, t, points, np.zeros(3))
    assert abs(factor - 20.0) < 0.2
    assert metric_scale(MetricScaleOptions(), R, t, points, np.zeros(3)) == (1.0, {"prior": None, "units": "sfm"})
    with pytest.raises(ConfigError, match="not both"):
        metric_scale(MetricScaleOptions(plane_distance=1.0, object_diameter=1.0), R, t, points, np.zeros(3))
