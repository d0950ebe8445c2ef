"""Composition G_multi: exact placement, dropout semantics, and index bookkeeping."""

from __future__ import annotations

import math

import torch

from moomins.geometry import matrix_to_quaternion, quaternion_to_matrix, random_rotations_exact_angle
from moomins.geometry import quaternion_multiply
from moomins.models.compose import compose_instances, gaussian_dropout_mask
from moomins.models.initialisers import sphere_surfels
from tests.rasterizers.dense_reference import dense_rasterize


def _poses(J: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = random_rotations_exact_angle(J, 70.0, generator=g).float()
    t = torch.stack([torch.linspace(-0.6, 0.6, J), torch.zeros(J), torch.full((J,), 4.0)], dim=1)
    return R, t


def test_quaternion_multiply_is_matrix_product() -> None:
    a, b = torch.randn(8, 4, dtype=torch.float64), torch.randn(8, 4, dtype=torch.float64)
    expected = quaternion_to_matrix(a) @ quaternion_to_matrix(b)
    assert torch.allclose(quaternion_to_matrix(quaternion_multiply(a, b)), expected, atol=1e-12)


def test_composed_surfels_are_the_canonical_ones_placed_by_each_pose() -> None:
    canonical = sphere_surfels(radius=0.2, count=50).activated()
    R, t = _poses(3)
    scene = compose_instances(canonical, R, t, torch.tensor([0, 2]))
    assert scene.means.shape == (100, 3)
    for block, j in enumerate([0, 2]):
        rows = slice(block * 50, (block + 1) * 50)
        assert torch.allclose(scene.means[rows], canonical.means @ R[j].T + t[j], atol=1e-6)
        rot = quaternion_to_matrix(scene.quats[rows])
        assert torch.allclose(rot, R[j] @ quaternion_to_matrix(canonical.quats), atol=1e-5)
        assert torch.equal(scene.instance_index[rows], torch.full((50,), j))
        assert torch.equal(scene.canonical_index[rows], torch.arange(50))
    assert torch.equal(scene.scales[:50], canonical.scales)
    assert torch.equal(scene.opacities[50:], canonical.opacities)


def test_instance_rendered_from_fixed_camera_equals_canonical_seen_from_inverse_camera() -> None:
    """Posing the object by T and looking from the identity camera is the same image as
    looking at the canonical object from the camera whose pose in the object frame is T^-1."""
    canonical = sphere_surfels(radius=0.3, count=60).activated()
    R, t = _poses(1, seed=3)
    K = torch.tensor([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])
    placed = compose_instances(canonical, R, t, torch.tensor([0]))
    features = torch.cat([placed.albedo + torch.linspace(0, 0.5, 60)[:, None], placed.roughness], -1)
    ours = dense_rasterize(placed.means, placed.quats, placed.scales, placed.opacities, features, K, 32, 24)
    # The "camera T^-1" path: world→camera of a camera at pose T^-1 in the object frame is T itself,
    # applied here with matrices only (no quaternion product).
    means = canonical.means @ R[0].T + t[0]
    quats = matrix_to_quaternion(R[0] @ quaternion_to_matrix(canonical.quats))
    theirs = dense_rasterize(means, quats, canonical.scales, canonical.opacities, features, K, 32, 24)
    assert ours["alpha"].max() > 0.5
    for key in ("features", "alpha", "depth", "normal"):
        assert torch.allclose(ours[key], theirs[key], atol=1e-5), key


def test_gaussian_dropout_is_shared_by_all_instances_and_rescales_opacity() -> None:
    canonical = sphere_surfels(radius=0.2, count=400).activated()
    R, t = _poses(4)
    keep = gaussian_dropout_mask(400, 0.3, torch.Generator().manual_seed(1))
    assert abs(keep.float().mean().item() - 0.7) < 0.07
    scene = compose_instances(canonical, R, t, torch.arange(4), keep, dropout_rate=0.3)
    n = int(keep.sum())
    assert scene.means.shape[0] == 4 * n
    for block in range(4):
        rows = slice(block * n, (block + 1) * n)
        assert torch.equal(scene.canonical_index[rows], torch.nonzero(keep).squeeze(1))
        assert torch.allclose(scene.opacities[rows], canonical.opacities[keep] / 0.7)
    assert bool(gaussian_dropout_mask(5, 0.0).all())
    assert gaussian_dropout_mask(3, 0.999999, torch.Generator().manual_seed(0)).sum() >= 1


def test_composition_is_differentiable_in_poses_and_surfels() -> None:
    surfels = sphere_surfels(radius=0.2, count=20)
    R, t = _poses(2)
    R, t = R.clone().requires_grad_(True), t.clone().requires_grad_(True)
    scene = compose_instances(surfels.activated(), R, t, torch.arange(2))
    (scene.means.sum() + scene.quats[:, 1].sum()).backward()
    assert R.grad is not None and t.grad is not None and math.isfinite(float(R.grad.abs().sum()))
    assert surfels.params["means"].grad is not None and surfels.params["quats"].grad is not None
