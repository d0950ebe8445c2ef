"""Visual hull carving (moomins.init.priors.visual_hull) and photo-painted albedo on analytic silhouettes."""

from __future__ import annotations

import numpy as np
import torch

from moomins.geometry import quaternion_to_matrix
from moomins.init.priors.visual_hull import carve_visual_hull, surfels_on_mesh
from moomins.models.initialisers import project_albedo, sphere_surfels

AXES = np.array([30.0, 18.0, 12.0])  # an ellipsoid: its silhouettes depend on the pose
K = torch.tensor([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]])
H, W = 120, 160


def _views(J: int = 24) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """J random poses of the ellipsoid 600 units in front of the camera and their exact masks."""
    gen = torch.Generator().manual_seed(3)
    R = torch.linalg.qr(torch.randn(J, 3, 3, generator=gen))[0]
    R = R * torch.sign(torch.linalg.det(R))[:, None, None]
    t = torch.tensor([0.0, 0.0, 600.0]).repeat(J, 1)
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).astype(np.float64) @ np.linalg.inv(K.numpy()).T
    masks = []
    for j in range(J):
        Rj, tj = R[j].double().numpy(), t[j].double().numpy()
        # the ray x = s d in the camera, in the object frame: o + s e with o = -R^T t, e = R^T d
        o = -Rj.T @ tj / AXES
        e = rays @ Rj / AXES
        a, b, c = (e * e).sum(1), 2 * e @ o, o @ o - 1.0
        masks.append((b * b - 4 * a * c > 0).reshape(H, W))
    return R.float(), t, torch.from_numpy(np.stack(masks))


def test_hull_of_exact_silhouettes_is_the_ellipsoid() -> None:
    R, t, masks = _views()
    hull = carve_visual_hull(R, t, K, masks, torch.zeros(3), 40.0, resolution=48, min_fraction=1.0)
    verts = np.asarray(hull.mesh.vertices)
    radial = np.sqrt(((verts / AXES) ** 2).sum(1))  # 1 on the ellipsoid
    # 24 silhouettes over-estimate a little (a visual hull contains the object) and one pixel
    # is ~2 units at this distance: within 12 %, and centred.
    assert hull.mesh.is_watertight and hull.mesh.volume > 0
    assert np.median(radial) > 0.97 and np.percentile(np.abs(radial - 1.0), 90) < 0.12
    assert np.abs(verts.mean(0)).max() < 2.0
    extent = verts.max(0) - verts.min(0)
    assert np.all(np.abs(extent / (2 * AXES) - 1.0) < 0.15), extent
    points, normals = surfels_on_mesh(hull.mesh, 500, seed=0)
    assert points.shape == (500, 3) and np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # outward normals: they point away from the centre
    assert np.mean((points * normals).sum(1) > 0) > 0.95


def test_a_wrong_pose_is_outvoted_by_min_fraction() -> None:
    R, t, masks = _views()
    t_bad = t.clone()
    t_bad[0, 0] += 25.0  # one instance far off: under min_fraction=1 it would cut the hull
    strict = carve_visual_hull(R, t_bad, K, masks, torch.zeros(3), 40.0, resolution=40, min_fraction=1.0)
    tolerant = carve_visual_hull(R, t_bad, K, masks, torch.zeros(3), 40.0, resolution=40, min_fraction=0.9)
    assert tolerant.mesh.volume > 10.0 * strict.mesh.volume > 0.0
    ellipsoid_volume = 4.0 / 3.0 * np.pi * AXES.prod()
    # a visual hull holds the object, and the one pixel of mask dilation adds ~10 % here
    assert 1.0 < tolerant.mesh.volume / ellipsoid_volume < 1.4


def test_project_albedo_takes_the_photo_colour_under_each_visible_surfel() -> None:
    surfels = sphere_surfels(radius=10.0, count=400, channels=3)
    R = torch.eye(3)[None].repeat(2, 1, 1)
    t = torch.tensor([[-40.0, 0.0, 600.0], [40.0, 0.0, 600.0]])
    image = torch.zeros(H, W, 3)
    image[:, : W // 2] = torch.tensor([1.0, 0.0, 0.0])  # left instance red, right one blue
    image[:, W // 2:] = torch.tensor([0.0, 0.0, 1.0])
    masks = torch.zeros(2, H, W, dtype=torch.bool)
    masks[0, :, : W // 2] = True
    masks[1, :, W // 2:] = True
    count = project_albedo(surfels, R, t, K, image, masks)
    a = surfels.activated()
    normals = quaternion_to_matrix(a.quats)[:, :, 2]
    front = normals[:, 2] < -0.2  # facing the camera (which looks along +z)
    back = normals[:, 2] > 0.2
    # the front hemisphere and, by perspective, a little beyond it
    assert int((normals[:, 2] < 0).sum()) <= count < int((normals[:, 2] < 0.1).sum())
    # both instances see the front half: their colours average to (0.5, 0, 0.5)
    assert torch.allclose(a.albedo[front], torch.tensor([0.5, 0.0, 0.5]).expand(int(front.sum()), 3))
    assert torch.allclose(a.albedo[back], torch.full((int(back.sum()), 3), 0.2))


def _hull_builder_case(J: int = 24):  # noqa: ANN202
    from moomins.configs.model import SurfelConfig
    from moomins.models.poses import InstancePoses
    from moomins.models.reinitialisers import HullBuilder
    from moomins.scene import MultiInstanceScene

    R, t, masks = _views(J)
    visible = np.zeros_like(masks.numpy())  # disjoint, inside each amodal mask: one pixel near the centre each
    for j in range(J):
        visible[j, 57 + j // 6, 77 + j % 6] = True
    assert (visible <= masks.numpy()).all()
    scene = MultiInstanceScene(image=np.zeros((H, W, 3), np.float32), K=K.double().numpy(),
                               visible_masks=visible, amodal_masks=masks.numpy())
    builder = HullBuilder(scene, SurfelConfig(count=300, hull_resolution=40, hull_min_fraction=0.9), seed=0)
    return builder, InstancePoses(R, t)


def test_the_hull_builder_sizes_its_box_by_the_masks_when_the_surfels_collapsed() -> None:
    builder, poses = _hull_builder_case()
    surfels = sphere_surfels(radius=10.0, count=200, channels=3)
    surfels.params["means"].data.zero_()  # every surfel at one point: no spread to size the box by
    assert builder.build(surfels, poses, None)
    means = surfels.params["means"].detach().numpy()
    radial = np.sqrt(((means / AXES) ** 2).sum(1))
    assert surfels.n == 300 and np.all(np.isfinite(means)) and 0.9 < np.median(radial) < 1.2


def test_a_hull_that_cannot_be_carved_leaves_the_surfels() -> None:
    builder, poses = _hull_builder_case()
    builder.masks = torch.zeros_like(builder.masks)
    builder.masks[:, :5, :5] = True  # silhouettes in a corner that no pose explains: an empty hull
    surfels = sphere_surfels(radius=10.0, count=200, channels=3)
    before = surfels.params["means"].detach().clone()
    assert not builder.build(surfels, poses, None)
    assert surfels.n == 200 and torch.equal(surfels.params["means"].detach(), before)
