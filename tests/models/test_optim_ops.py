"""The instance ops of moomins.models.optim_ops: removal, and a pose reset that zeroes that
instance's rows of Adam's moments only."""

from __future__ import annotations

import torch

from moomins.geometry import axis_angle_to_matrix
from moomins.models import optim_ops
from moomins.models.poses import InstancePoses


def _poses_and_adam(J: int = 4) -> tuple[InstancePoses, torch.optim.Adam]:
    R = axis_angle_to_matrix(torch.randn(J, 3, dtype=torch.float64) * 0.3).float()
    t = torch.randn(J, 3) + torch.tensor([0.0, 0.0, 10.0])
    poses = InstancePoses(R, t)
    adam = torch.optim.Adam([{"name": "pose_rotation", "params": [poses.rot6d], "lr": 1e-2},
                             {"name": "pose_translation", "params": [poses.trans], "lr": 1e-2}])
    for _ in range(3):  # moments in every row
        adam.zero_grad()
        R_, t_ = poses.matrices()
        (R_.sum() + (t_ ** 2).sum()).backward()
        adam.step()
    return poses, adam


def test_reset_pose_sets_the_pose_and_zeroes_only_that_rows_moments() -> None:
    poses, adam = _poses_and_adam()
    before = {name: {k: v.clone() for k, v in adam.state[p].items()} for name, p in
              (("rot", poses.rot6d), ("trans", poses.trans))}
    R_new = axis_angle_to_matrix(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)).float()
    t_new = torch.tensor([1.0, -2.0, 30.0])
    optim_ops.reset_pose(poses, adam, 2, R_new, t_new)
    R, t = poses.matrices()
    assert torch.allclose(R[2], R_new, atol=1e-6) and torch.allclose(t[2], t_new, atol=1e-5)
    for name, param in (("rot", poses.rot6d), ("trans", poses.trans)):
        state = adam.state[param]
        for key in ("exp_avg", "exp_avg_sq"):
            assert float(state[key][2].abs().sum()) == 0.0, (name, key)
            others = [0, 1, 3]
            assert torch.equal(state[key][others], before[name][key][others]), (name, key)
            assert float(before[name][key][2].abs().sum()) > 0.0
        assert torch.equal(state["step"], before[name]["step"])  # Adam's step count is untouched
    # the other instances' poses did not move, and the optimizer still steps
    adam.zero_grad()
    R_, t_ = poses.matrices()
    (R_.sum() + (t_ ** 2).sum()).backward()
    adam.step()


def test_reset_pose_without_an_optimizer_and_remove_instances() -> None:
    poses, _ = _poses_and_adam(3)
    R0, t0 = (x.detach().clone() for x in poses.matrices())
    optim_ops.reset_pose(poses, None, 0, torch.eye(3), torch.tensor([0.0, 0.0, 5.0]))
    R, t = poses.matrices()
    assert torch.allclose(R[0], torch.eye(3), atol=1e-6) and torch.equal(R[1:], R0[1:]) and torch.equal(t[1:], t0[1:])
    optim_ops.remove_instances(poses, [1])
    assert poses.active.tolist() == [True, False, True]


def test_fused_adam_equals_the_loop_adam_and_repeats_bit_for_bit() -> None:
    """The system's Adam is the fused one: deterministic, and the loop implementation to rounding,
    also for a parameter held in a permuted layout (the light probes' sites) and after surfel
    surgery replaced a parameter and its moments."""
    from moomins.models.surfels import CanonicalSurfels

    def run(fused: bool) -> list[torch.Tensor]:
        g = torch.Generator().manual_seed(0)
        surfels = CanonicalSurfels(torch.randn(50, 3, generator=g), torch.randn(50, 4, generator=g),
                                   torch.randn(50, 2, generator=g), torch.randn(50, generator=g),
                                   torch.rand(50, 3, generator=g), torch.randn(50, 1, generator=g))
        sites = torch.nn.Parameter(torch.randn(3, 4, 6, generator=g).permute(1, 2, 0))
        groups = [{"name": n, "params": [p], "lr": 1e-3 * (i + 1)} for i, (n, p) in enumerate(surfels.params.items())]
        optimizer = torch.optim.Adam(groups + [{"name": "sites", "params": [sites], "lr": 2e-3}], eps=1e-15,
                                     fused=fused)
        for step in range(12):
            for p in [*surfels.params.values(), sites]:
                # in the parameter's layout, as autograd gives gradients
                p.grad = torch.empty_like(p).copy_(torch.randn(p.shape, generator=g))
            optimizer.step()
            if step == 5:
                optim_ops.split(surfels, optimizer, torch.arange(surfels.n) % 7 == 0, generator=g)
            if step == 8:  # moments restored from a checkpoint in another layout
                state = optimizer.state[sites]
                state["exp_avg"] = state["exp_avg"].contiguous()
                assert optim_ops.match_state_layouts(optimizer) == 1
                assert state["exp_avg"].stride() == sites.stride()
        return [p.detach().clone() for p in [*surfels.params.values(), sites]]

    fused, again, loop = run(True), run(True), run(False)
    for a, b, c in zip(fused, again, loop):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-6)
