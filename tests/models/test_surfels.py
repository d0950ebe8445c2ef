"""Canonical surfels, their initialisers and the pose module."""

from __future__ import annotations

import numpy as np
import torch

from moomins.geometry import quaternion_to_matrix, random_rotations_exact_angle, rotation_angle_deg
from moomins.geometry import fibonacci_sphere
from moomins.models.initialisers import point_cloud_surfels, sphere_surfels
from moomins.models.poses import InstancePoses
from moomins.models.surfels import CanonicalSurfels
from moomins.registry import SURFEL_INITIALISERS


def test_sphere_surfels_are_tangent_with_outward_normals() -> None:
    surfels = sphere_surfels(radius=2.0, count=300, channels=1)
    a = surfels.activated()
    radial = a.means / a.means.norm(dim=-1, keepdim=True)
    normals = quaternion_to_matrix(a.quats)[:, :, 2]
    assert torch.allclose(a.means.norm(dim=-1), torch.full((300,), 2.0), atol=1e-5)
    assert torch.allclose((normals * radial).sum(-1), torch.ones(300), atol=1e-5)
    # Scales follow the spacing of points on the sphere: sqrt(4 pi r^2 / N) within a factor 2.
    spacing = (4 * np.pi * 4.0 / 300) ** 0.5
    assert 0.3 * spacing < float(a.scales.mean()) < 2.0 * spacing
    assert torch.allclose(a.opacities, torch.full((300,), 0.1), atol=1e-6)
    assert a.albedo.shape == (300, 1) and torch.allclose(a.roughness, torch.full((300, 1), 0.5))
    assert SURFEL_INITIALISERS.get("sphere") is sphere_surfels


def test_fibonacci_sphere_is_nearly_uniform() -> None:
    d = fibonacci_sphere(2000, phase=0.5)
    assert torch.allclose(d.norm(dim=-1), torch.ones(2000), atol=1e-6)
    assert float(d.mean(0).norm()) < 1e-3


def test_point_cloud_surfels_take_points_colours_and_spacing() -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3))
    colours = rng.uniform(size=(200, 3))
    surfels = point_cloud_surfels(points, colours)
    a = surfels.activated()
    assert torch.allclose(a.means.double(), torch.from_numpy(points), atol=1e-6)
    assert torch.allclose(a.albedo.double(), torch.from_numpy(colours), atol=1e-6)
    grey = point_cloud_surfels(points, colours, channels=1).activated()
    assert torch.allclose(grey.albedo[:, 0].double(), torch.from_numpy(colours.mean(1)), atol=1e-6)


def test_checkpoint_restores_after_the_surfel_count_changed() -> None:
    trained = sphere_surfels(radius=1.0, count=10)
    grown = {k: torch.cat([v.detach(), v.detach()[:5] + 1.0]) for k, v in trained.params.items()}
    trained.replace(grown)
    state = trained.state_dict()
    fresh = sphere_surfels(radius=1.0, count=10)
    fresh.load_state_dict(state)
    assert fresh.n == 15
    for name, value in trained.params.items():
        assert torch.equal(fresh.params[name], value)


def test_instance_poses_roundtrip_and_translation_units() -> None:
    g = torch.Generator().manual_seed(0)
    R = random_rotations_exact_angle(5, 40.0, generator=g)
    t = torch.tensor([[0.0, 0.0, 600.0]]).repeat(5, 1) + torch.randn(5, 3, generator=g) * 50
    poses = InstancePoses(R, t)
    R2, t2 = poses.matrices()
    assert torch.allclose(R2, R.float(), atol=1e-5) and torch.allclose(t2, t.float(), atol=1e-3)
    # The optimised translation is t / L with L the median camera distance (see poses.py).
    assert abs(float(poses.trans_scale) - float(t[:, 2].median())) < 1e-3
    assert float(poses.trans.detach().abs().max()) < 2.0
    poses.remove([1, 3])
    assert poses.active.tolist() == [True, False, True, False, True]
    assert float(rotation_angle_deg(R2[0].T.double() @ R[0].double())) < 1e-3


def test_surfels_reject_inconsistent_shapes() -> None:
    n = 4
    try:
        CanonicalSurfels(torch.zeros(n, 3), torch.zeros(n, 4), torch.zeros(n, 3), torch.zeros(n),
                         torch.zeros(n, 3), torch.zeros(n, 1))
    except ValueError as error:
        assert "log_scales" in str(error)
    else:
        raise AssertionError("a (N,3) log_scales must be rejected")
