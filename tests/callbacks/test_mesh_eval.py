"""The mesh evaluator: writes the mesh and measures d_c in GT units through the pose alignment,
which maps the ESTIMATED object frame into the GT object frame (x_gt = s R x_est + t)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from moomins.callbacks.mesh_eval import MeshEvaluator
from moomins.configs.callbacks import MeshEvalConfig
from moomins.eval.mesh import MeshOptions
from moomins.rasterizers import get_rasterizer
from moomins.geometry import axis_angle_to_matrix
from moomins.models.surfels import CanonicalSurfels
from tests.eval.test_mesh import cube_surfels

HALF = np.array([1.0, 0.8, 0.6])  # an asymmetric box: a wrong rotation or direction shows


class _System:
    def __init__(self) -> None:
        means, quats, scales, opacities = cube_surfels(1.0, 14)
        means = means * torch.tensor(HALF, dtype=torch.float32)
        self.surfels = CanonicalSurfels(means, quats, torch.log(scales * 0.8), torch.logit(opacities),
                                        torch.zeros(len(means), 1), torch.zeros(len(means), 1))
        self.rasterize = get_rasterizer("auto")
        self.global_step = 0


def _gt_and_alignment() -> tuple[object, tuple]:
    import trimesh

    s = 2.5
    R = axis_angle_to_matrix(torch.tensor([0.4, -0.3, 0.5], dtype=torch.float64)).numpy()
    t = np.array([10.0, -5.0, 3.0])
    gt = trimesh.creation.box(extents=2 * HALF)
    vertices, faces = trimesh.remesh.subdivide_to_size(gt.vertices, gt.faces, max_edge=0.05)
    return trimesh.Trimesh(s * vertices @ R.T + t, faces), (s, R, t)


def test_chamfer_through_the_alignment_is_small_in_gt_units_and_the_mesh_is_written(tmp_path: Path) -> None:
    gt, alignment = _gt_and_alignment()
    options = MeshOptions(n_views=60, resolution=64, voxels_per_radius=30)  # coarse: frames are the point
    evaluator = MeshEvaluator(tmp_path, gt, MeshEvalConfig(mesh=options, icp=False))
    system = _System()
    out = evaluator(system, "final", alignment)
    s = alignment[0]
    assert (tmp_path / "mesh.ply").is_file() and out.faces > 1000
    # GT units: 3 % of the GT box's half length (s x 1.0); a wrong direction, rotation or scale of
    # the alignment would put the meshes apart by about the box's size.
    assert out.chamfer is not None and out.chamfer < 0.03 * s, out
    assert out.chamfer_est_to_gt < 0.03 * s and out.chamfer_gt_to_est < 0.03 * s
    # A stage that is not configured does nothing.
    final_only = MeshEvaluator(tmp_path, gt, MeshEvalConfig(mesh=options, stages=["final"]))
    assert final_only(system, "init", alignment) is None


def test_without_gt_mesh_only_the_mesh_is_made(tmp_path: Path) -> None:
    options = MeshOptions(n_views=60, resolution=32, voxels_per_radius=15)
    out = MeshEvaluator(tmp_path, None, MeshEvalConfig(mesh=options))(_System(), "init", None)
    assert out.chamfer is None and out.faces > 0 and (tmp_path / "mesh_init.ply").is_file()


def test_init_mesh_is_of_the_surfels_made_opaque(tmp_path: Path) -> None:
    system = _System()
    with torch.no_grad():
        system.surfels.params["opacity_logits"].fill_(float(torch.logit(torch.tensor(0.02))))  # nearly transparent
    options = MeshOptions(n_views=60, resolution=32, voxels_per_radius=15)
    evaluator = MeshEvaluator(tmp_path, None, MeshEvalConfig(mesh=options))
    assert evaluator(system, "init", None).faces > 0
    assert evaluator(system, "final", None).faces == 0  # nothing reaches alpha 0.5
    transparent = MeshEvaluator(tmp_path, None, MeshEvalConfig(mesh=options, opaque_init=False))
    assert transparent(system, "init", None).faces == 0


def test_a_runaway_icp_scale_falls_back_to_the_pose_alignment(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    import moomins.eval.chamfer as chamfer_module

    calls = []

    def fake(mesh, gt, init_sim3=None, icp=True, **kwargs):  # noqa: ANN001, ANN202
        calls.append(icp)
        scale = 1e-9 if icp else float(init_sim3[0])  # ICP "collapses" the estimate
        return chamfer_module.ChamferResult(0.0 if icp else 1.0, 0.0, 0.0, (scale, np.eye(3), np.zeros(3)),
                                            5, 0.0, True)

    monkeypatch.setattr(chamfer_module, "chamfer_distance", fake)
    gt, alignment = _gt_and_alignment()
    evaluator = MeshEvaluator(tmp_path, gt, MeshEvalConfig(mesh=MeshOptions(n_views=60, resolution=32,
                                                                            voxels_per_radius=15)))
    out = evaluator(_System(), "final", alignment)
    assert calls == [True, False] and out.chamfer == 1.0


def test_a_pose_alignment_with_its_origin_off_is_registered_from_the_centroids(tmp_path: Path) -> None:
    """The pose alignment's translation holds the rotation errors x the camera distance (19 mm on
    a 37 mm die with 8 instances): a mesh that is right must still measure as right."""
    gt, (s, R, t) = _gt_and_alignment()
    off = (s, R, t + np.array([0.5, -0.4, 0.3]) * s)  # half the box's half-length and more, each axis
    options = MeshOptions(n_views=60, resolution=64, voxels_per_radius=30)
    system = _System()
    for icp in (False, True):
        out = MeshEvaluator(tmp_path, gt, MeshEvalConfig(mesh=options, icp=icp))(system, "final", off)
        assert out.chamfer is not None and out.chamfer < 0.03 * s, (icp, out)
    # a right alignment stays the start (the centroids of a partial or noisy mesh are not better)
    from moomins.eval.chamfer import best_start, centroid_start
    import trimesh

    mesh = trimesh.load(tmp_path / "mesh.ply")
    _, errors = best_start(mesh, gt, [(s, R, t), centroid_start(mesh, gt, off)])
    assert errors[0] < 0.03 * s and errors[1] < 0.03 * s
    assert best_start(mesh, gt, [off, (s, R, t)])[0] == 1
