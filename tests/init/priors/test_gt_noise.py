"""init=gt_noise: exact perturbation magnitudes and the silhouette-sized sphere."""

from __future__ import annotations

import numpy as np
import pytest

from moomins.errors import ConfigError
from moomins.geometry import rotation_angle_deg
from moomins.init.priors.gt_noise import gt_noise_initialisation, perturb_poses, silhouette_radius
from moomins.scene import MultiInstanceScene

H, W, F = 120, 200, 250.0


def _disc_scene(radius: float, depths: list[float], occlude_first: bool = False) -> MultiInstanceScene:
    """Spheres of ``radius`` at ``depths`` side by side: their masks are discs of f r / z px."""
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:H, 0:W]
    J = len(depths)
    amodal = np.zeros((J, H, W), bool)
    t = np.zeros((J, 3))
    for j, z in enumerate(depths):
        cu = 30 + j * (W - 60) / max(J - 1, 1)
        amodal[j] = (u - cu) ** 2 + (v - 60) ** 2 <= (F * radius / z) ** 2
        t[j] = [(cu - K[0, 2]) * z / F, 0.0, z]
    visible = amodal.copy()
    if occlude_first:
        visible[0, :, :40] = False
    return MultiInstanceScene(image=np.zeros((H, W, 3), np.float32), K=K, visible_masks=visible,
                              amodal_masks=amodal, gt_R=np.eye(3)[None].repeat(J, 0), gt_t=t,
                              diameter=2 * radius, units="mm")


def test_silhouette_radius_recovers_the_sphere_within_a_pixel() -> None:
    scene = _disc_scene(10.0, [200.0, 220.0, 250.0, 240.0])
    r = silhouette_radius(scene, scene.gt_t)
    # discs of ~11 px radius: one pixel of rasterisation is ~10 % of the radius at most
    assert abs(r - 10.0) < 0.5


def test_occluded_instances_do_not_shrink_the_sphere() -> None:
    scene = _disc_scene(10.0, [200.0, 220.0, 250.0, 240.0], occlude_first=True)
    assert abs(silhouette_radius(scene, scene.gt_t) - 10.0) < 0.5


def test_noise_is_exact_and_the_radius_options() -> None:
    scene = _disc_scene(10.0, [200.0, 220.0, 250.0, 240.0])
    init = gt_noise_initialisation(scene, {"rot_deg": 5.0, "trans": 3.0, "radius": "silhouette",
                                           "radius_scale": 1.0}, seed=1)
    dR = init.R @ np.transpose(scene.gt_R, (0, 2, 1))
    assert np.allclose(rotation_angle_deg(dR), 5.0, atol=1e-9)
    assert np.allclose(np.linalg.norm(init.t - scene.gt_t, axis=1), 3.0, atol=1e-9)
    assert abs(init.radius - 10.0) < 1.0 and init.geometry == "sphere"
    exact = {"rot_deg": 0.0, "trans": 0.0, "radius_scale": 1.0}
    assert gt_noise_initialisation(scene, {**exact, "radius": "diameter"}).radius == 10.0
    assert gt_noise_initialisation(scene, {**exact, "radius": 7.5}).radius == 7.5
    # the default scale: 0.85 x the silhouette's radius
    default = gt_noise_initialisation(scene, {"rot_deg": 0.0, "trans": 0.0}).radius
    assert default == pytest.approx(0.85 * silhouette_radius(scene, scene.gt_t))
    assert gt_noise_initialisation(scene, {"rot_deg": 0.0, "trans": 0.0, "radius": 7.5,
                                           "radius_scale": 0.5}).radius == 3.75
    with pytest.raises(ConfigError, match="init.radius"):
        gt_noise_initialisation(scene, {"rot_deg": 0.0, "trans": 0.0, "radius": "huge"})


def test_the_defaults_are_the_schemas_and_the_composed_config_gives_the_same_poses() -> None:
    """A plain dict, the composed ``init=gt_noise`` and the paper's 5 deg / 30 mm with a
    silhouette sphere (x 0.85) give the same arrays: the defaults have one home (GtNoiseOptions)."""
    from tests.conftest import compose_config

    scene = _disc_scene(10.0, [200.0, 220.0, 250.0, 240.0])
    plain = gt_noise_initialisation(scene, {}, seed=4)
    composed = gt_noise_initialisation(scene, compose_config(["init=gt_noise"]).init, seed=4)
    R, t = perturb_poses(scene.gt_R, scene.gt_t, 5.0, 30.0, seed=4)
    for init in (plain, composed):
        assert np.array_equal(init.R, R) and np.array_equal(init.t, t)
        assert init.radius == 0.85 * silhouette_radius(scene, t)
    with pytest.raises(ConfigError, match=r"unknown keys \['init.rot'\].*'rot_deg'"):
        gt_noise_initialisation(scene, {"rot": 5.0})
    with pytest.raises(ConfigError, match="init.trans must be float, got 'far'"):
        gt_noise_initialisation(scene, {"trans": "far"})


def test_outliers_are_turned_by_exactly_their_angle_and_reported() -> None:
    from moomins.init.priors.gt_noise import turn_outliers

    R = np.repeat(np.eye(3)[None], 6, axis=0)
    chosen = turn_outliers(R, 2, 120.0, seed=4)
    assert len(chosen) == 2 and chosen == sorted(chosen)
    angles = rotation_angle_deg(R)
    assert np.allclose(angles[chosen], 120.0, atol=1e-4)
    assert np.allclose(np.delete(angles, chosen), 0.0)
    with pytest.raises(ConfigError, match="init.outliers"):
        turn_outliers(R, 7, 120.0, seed=0)
