"""The sphere that stands in for a too sparse SfM cloud: sized by the instances in front of the camera."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.errors import MoominsError
from moomins.init.sfm.finish import _geometry
from moomins.scene import MultiInstanceScene


def _scene() -> MultiInstanceScene:
    visible = np.zeros((3, 40, 60), bool)
    v, u = np.mgrid[0:40, 0:60]
    for j, cu in enumerate((10, 30, 50)):
        visible[j] = (u - cu) ** 2 + (v - 20) ** 2 <= 25  # discs of radius 5 px
    K = np.array([[100.0, 0, 30], [0, 100.0, 20], [0, 0, 1]])
    return MultiInstanceScene(image=np.zeros((40, 60, 3), np.float32), K=K, visible_masks=visible)


def test_sphere_radius_ignores_instances_behind_the_camera() -> None:
    scene = _scene()
    t = np.array([[0.0, 0, 2.0], [0.0, 0, 2.0], [0.0, 0, -2.0]])  # one left behind by an unresolved flip
    geometry = _geometry(scene, np.zeros((0, 3)), None, t, min_points=10)
    area = scene.visible_masks[0].sum()
    assert geometry["geometry"] == "sphere"
    assert geometry["radius"] == pytest.approx(np.sqrt(area / np.pi) * 2.0 / 100.0)
    with pytest.raises(MoominsError, match="behind the camera"):
        _geometry(scene, np.zeros((0, 3)), None, -np.abs(t), min_points=10)
