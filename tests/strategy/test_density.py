"""Multi-instance ADC: statistics (Eq. tau_new vs the standard rule), clone/split/prune on a
constructed gradient pattern, Adam state alignment, opacity reset, schedule and cap."""

from __future__ import annotations

import math

import pytest
import torch

from moomins.configs.callbacks import DensityConfig, RemovalConfig
from moomins.configs.model import ModelConfig
from moomins.errors import ConfigError
from moomins.geometry import quaternion_to_matrix
from moomins.models import optim_ops
from moomins.models.compose import compose_instances
from moomins.schedule import Schedule, scaled_density_steps
from moomins.strategy.density import (
    DensityState,
    DensityStrategy,
    RenderInfo,
    accumulate,
    canonical_screen_radii,
    densify_and_prune,
    mean_gradient,
    screen_radii,
)
from tests.strategy.fakes import FakeSystem, camera, make_surfels

TAU = 0.0002


def _identity_poses(n: int, z: float = 2.0) -> tuple[torch.Tensor, torch.Tensor]:
    R = torch.eye(3).repeat(n, 1, 1)
    t = torch.tensor([[0.0, 0.0, z]]).repeat(n, 1)
    return R, t


def test_multi_instance_counts_every_visible_copy_and_standard_counts_once() -> None:
    # 3 canonical surfels x 3 instances. Surfel 0 visible in all three, 1 in one, 2 in none.
    canonical = torch.tensor([0, 1, 2, 0, 1, 2, 0, 1, 2])
    visible = torch.tensor([1, 1, 0, 1, 0, 0, 1, 0, 0], dtype=torch.bool)
    grad = torch.tensor([[3e-4, 4e-4], [1e-4, 0.0], [9.0, 9.0],
                         [-3e-4, -4e-4], [5.0, 5.0], [9.0, 9.0],
                         [0.0, 1e-4], [7.0, 7.0], [9.0, 9.0]])
    multi = DensityState.zeros(3)
    accumulate(multi, grad, visible, canonical, "multi_instance")
    assert multi.count.tolist() == [3.0, 1.0, 0.0]
    assert torch.allclose(multi.grad_sum, torch.tensor([5e-4 + 5e-4 + 1e-4, 1e-4, 0.0]))
    standard = DensityState.zeros(3)
    accumulate(standard, grad, visible, canonical, "standard")
    assert standard.count.tolist() == [1.0, 1.0, 0.0]
    # One Gaussian, one gradient: the norm of the SUM of the copies' gradients (here they cancel
    # but for (0, 1e-4)).
    assert torch.allclose(standard.grad_sum, torch.tensor([1e-4, 1e-4, 0.0]))
    assert torch.allclose(mean_gradient(multi), torch.tensor([11e-4 / 3, 1e-4, 0.0]))
    with pytest.raises(ValueError):
        accumulate(multi, grad, visible, canonical, "nonsense")


def test_a_surfel_rendered_by_three_instances_counts_three_in_one_step() -> None:
    from moomins.rasterizers import get_rasterizer

    surfels = make_surfels(torch.zeros(1, 3), torch.full((1, 2), 0.05), torch.full((1,), 0.8))
    # Three instances in view (left, centre, right) and one behind the camera.
    R = torch.eye(3).repeat(4, 1, 1)
    t = torch.tensor([[-0.3, 0.0, 2.0], [0.0, 0.0, 2.0], [0.3, 0.1, 2.0], [0.0, 0.0, -2.0]])
    scene = compose_instances(surfels.activated(), R, t, torch.arange(4))
    out = get_rasterizer("torch")(scene.means, scene.quats, scene.scales, scene.opacities,
                                   torch.ones(4, 1), camera(), 64, 64, near=0.01, far=100.0)
    # A loss whose gradient moves each copy differently: the image's weighted centre of mass.
    weights = torch.linspace(0.0, 1.0, 64)[None, :, None]
    (out.features * weights).sum().backward()
    state = DensityState.zeros(1)
    accumulate(state, out.means2d.grad, out.visible, scene.canonical_index, "multi_instance")
    assert out.visible.tolist() == [True, True, True, False]
    assert state.count.tolist() == [3.0]
    norms = out.means2d.grad.norm(dim=-1)
    assert bool((norms[:3] > 0).all())
    assert torch.allclose(state.grad_sum, norms[:3].sum()[None])


def _densify(system: FakeSystem, state: DensityState, config: DensityConfig, prune_big: bool):  # noqa: ANN202
    """densify_and_prune on the fake system, screen radii over its two instances."""
    return densify_and_prune(system.surfels, system.optimizer, state, config, system.extent, prune_big,
                             lambda: canonical_screen_radii(system.compose(torch.arange(system.poses.J)),
                                                            system.surfels.n, system.K))


def _schedule(adc: DensityConfig, max_steps: int, shape_start_fraction: float = 0.0) -> Schedule:
    model = ModelConfig(shape_start_fraction=shape_start_fraction)
    return Schedule.build(model, adc, RemovalConfig(enabled=False), max_steps, object_px=0.0)


def _info(system: FakeSystem, means2d: torch.Tensor) -> RenderInfo:
    """The info of a render of both instances whose means2d gradient is ``means2d.grad``."""
    return RenderInfo(means2d, torch.ones(means2d.shape[0], dtype=torch.bool),
                      torch.arange(system.surfels.n).repeat(2), system.surfels.n, system.K, 64, 64)


def _pattern_system() -> tuple[FakeSystem, DensityState]:
    """Eight surfels with a constructed gradient pattern (ids = rows):

    0 high grad, small  -> clone        1 high grad, large -> split
    2 low grad          -> untouched    3 opacity 0.01     -> pruned
    4 grad just below tau -> untouched  5 high grad, never visible -> untouched
    6 world size 0.2 > 0.1 extent       7 screen radius 27 px > 20 px (world size 0.09)
    """
    means = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [-0.2, 0.0, 0.0], [0.0, 0.2, 0.0],
                          [0.0, -0.2, 0.0], [0.3, 0.3, 0.0], [-0.3, 0.3, 0.0], [0.3, -0.3, 0.0]])
    scales = torch.tensor([[0.005, 0.004], [0.05, 0.03], [0.02, 0.02], [0.02, 0.02],
                           [0.02, 0.02], [0.005, 0.005], [0.2, 0.01], [0.09, 0.02]])
    opacities = torch.tensor([0.5, 0.5, 0.5, 0.01, 0.5, 0.5, 0.5, 0.5])
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(8, 1)
    quats[1] = torch.nn.functional.normalize(torch.tensor([0.8, 0.3, -0.4, 0.2]), dim=0)  # a tilted normal
    surfels = make_surfels(means, scales, opacities, quats=quats)
    R, t = _identity_poses(2, z=2.0)
    system = FakeSystem(surfels, R, t, camera(f=200.0), extent=1.0)
    # Per-copy gradient norms over two instances; surfel 5 is invisible in both.
    per_copy = torch.tensor([1e-3, 1e-3, 1e-4, 1e-4, 1.9e-4, 5e-3, 1e-4, 1e-4])
    grad = torch.stack([per_copy, torch.zeros(8)], dim=-1).repeat(2, 1)
    visible = torch.ones(16, dtype=torch.bool)
    visible[[5, 13]] = False
    state = DensityState.zeros(8, generator=torch.Generator().manual_seed(0))
    accumulate(state, grad, visible, torch.arange(8).repeat(2), "multi_instance")
    return system, state


def _adam_step_with_row_gradients(system: FakeSystem) -> None:
    """One Adam step where every row r of every surfel parameter has gradient (id_r + 1)."""
    ids = system.surfels.params["albedo"].detach()[:, 0]
    for param in system.surfels.params.values():
        shape = (-1,) + (1,) * (param.dim() - 1)
        param.grad = (ids + 1.0).reshape(shape).expand_as(param).clone()
    system.optimizer.step()
    system.optimizer.zero_grad(set_to_none=True)


def test_densify_clones_splits_prunes_exactly_the_constructed_surfels_and_keeps_adam_aligned() -> None:
    system, state = _pattern_system()
    _adam_step_with_row_gradients(system)
    before = {name: p.detach().clone() for name, p in system.surfels.params.items()}
    config = DensityConfig(grad_threshold=TAU)
    counts = _densify(system, state, config, prune_big=False)
    assert vars(counts) == {"cloned": 1, "split": 1, "pruned": 1, "surfels": 9}
    ids = system.surfels.params["albedo"].detach()[:, 0].round().long().tolist()
    # kept originals (1 split away, 3 pruned), then the clone of 0, then the two children of 1.
    assert ids == [0, 2, 4, 5, 6, 7, 0, 1, 1]

    p = {name: v.detach() for name, v in system.surfels.params.items()}
    for name in p:  # the clone is an exact copy
        assert torch.equal(p[name][6], before[name][0])
    children = slice(7, 9)
    normal = quaternion_to_matrix(before["quats"][1:2])[0, :, 2]
    offsets = p["means"][children] - before["means"][1]
    assert torch.allclose(offsets @ normal, torch.zeros(2), atol=1e-6)  # in the tangent plane
    assert float(offsets.norm(dim=-1).min()) > 0 and not torch.equal(offsets[0], offsets[1])
    assert torch.allclose(p["log_scales"][children], before["log_scales"][1] - math.log(1.6), atol=1e-6)
    for name in ("quats", "opacity_logits", "roughness_logits"):
        assert torch.equal(p[name][children], before[name][1:2].expand_as(p[name][children]))

    # Adam moments: kept rows keep theirs (exp_avg = 0.1 (id + 1) after one step), new rows zero.
    optim_ops.check_aligned(system.surfels, system.optimizer)
    for name, param in system.surfels.params.items():
        state_p = system.optimizer.state[param]
        assert float(state_p["step"]) == 1.0
        m = state_p["exp_avg"].reshape(param.shape[0], -1)[:, 0]
        v = state_p["exp_avg_sq"].reshape(param.shape[0], -1)[:, 0]
        expected_m = torch.tensor([0.1 * (i + 1) for i in ids[:6]] + [0.0, 0.0, 0.0])
        expected_v = torch.tensor([0.001 * (i + 1) ** 2 for i in ids[:6]] + [0.0, 0.0, 0.0])
        assert torch.allclose(m, expected_m, atol=1e-6), name
        assert torch.allclose(v, expected_v, atol=1e-6), name
    # The statistics are reset to the new count, and the optimizer still steps.
    assert state.grad_sum.shape == (9,) and float(state.count.sum()) == 0.0
    _adam_step_with_row_gradients(system)


def test_size_pruning_after_the_first_reset_removes_world_and_screen_giants() -> None:
    system, state = _pattern_system()
    radii = screen_radii(*(lambda s: (s.means, s.quats, s.scales))(system.compose(torch.arange(2))), system.K)
    assert radii.shape == (16,)
    counts = _densify(system, state, DensityConfig(grad_threshold=TAU), prune_big=True)
    ids = system.surfels.params["albedo"].detach()[:, 0].round().long().tolist()
    assert ids == [0, 2, 4, 5, 0, 1, 1]  # 6 (world size) and 7 (screen radius) pruned too
    assert counts.pruned == 3


def test_screen_radius_matches_a_fronto_parallel_disc() -> None:
    means = torch.tensor([[0.0, 0.0, 2.0], [0.1, -0.1, 4.0]])
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    scales = torch.tensor([[0.09, 0.02], [0.01, 0.05]])
    radii = screen_radii(means, quats, scales, camera(f=200.0))
    # 3 sigma x focal / depth, the larger axis; a disc off the axis is slightly larger (perspective).
    assert abs(float(radii[0]) - 3 * 0.09 * 200 / 2.0) < 1e-3
    assert 3 * 0.05 * 200 / 4.0 - 1e-3 < float(radii[1]) < 3 * 0.05 * 200 / 4.0 * 1.01


def test_max_surfels_caps_growth_keeping_the_largest_gradients() -> None:
    system, state = _pattern_system()
    counts = _densify(system, state, DensityConfig(grad_threshold=TAU, max_surfels=9), prune_big=False)
    # Budget 1: of the candidates 0 and 1 (same gradient), the argsort keeps one; 5 is invisible.
    assert counts.cloned + counts.split == 1
    full_system, full_state = _pattern_system()
    counts = _densify(full_system, full_state, DensityConfig(grad_threshold=TAU, max_surfels=8), prune_big=False)
    assert counts.cloned + counts.split == 0 and counts.surfels == 7


def test_schedule_scales_with_the_run_and_keeps_a_minimum_interval() -> None:
    full = scaled_density_steps(DensityConfig(), 30000, ModelConfig())
    assert (full.densify_from, full.densify_until, full.densify_every, full.reset_every) == (500, 15000, 100, 3000)
    short = scaled_density_steps(DensityConfig(), 3000, ModelConfig())
    assert (short.densify_from, short.densify_until, short.densify_every, short.reset_every) == (50, 1500, 10, 300)
    tiny = scaled_density_steps(DensityConfig(), 300, ModelConfig())
    assert tiny.densify_every == 10 and tiny.densify_from == 5
    # The reset needs ~100 absolute steps to recover (the opacity lr is per step): never < 200.
    assert tiny.reset_every == 200 and tiny.reset_pause == 100
    assert [full.paused(k) for k in (3000, 3001, 3099, 3100, 15000 + 50)] == [False, True, True, False, False]


def test_strategy_resets_opacity_on_schedule_and_zeroes_its_moments() -> None:
    means = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
    surfels = make_surfels(means, torch.full((3, 2), 0.02), torch.tensor([0.9, 0.5, 0.005]))
    R, t = _identity_poses(2)
    system = FakeSystem(surfels, R, t, camera(), extent=1.0)
    config = DensityConfig(prune_opacity=0.0)
    schedule = _schedule(config, max_steps=3000)  # (50, 1500, 10, 300)
    strategy = DensityStrategy(config, seed=0)
    state = strategy.initialize_state(system.surfels.n)
    resets_seen, densify_steps = [], []
    for step in range(1, 701):
        _adam_step_with_row_gradients(system)
        means2d = torch.zeros(6, 2, requires_grad=True)
        means2d.grad = torch.full((6, 2), 1e-5)  # below tau: no growth
        before = torch.sigmoid(system.surfels.params["opacity_logits"].detach().clone())
        change = strategy.step_post_backward(system.surfels, system.optimizer, state, schedule.events(step),
                                             _info(system, means2d), system.extent,
                                             lambda: system.compose(torch.arange(2)))
        if change.densification is not None:
            densify_steps.append(step)
        if change.opacity_reset:
            resets_seen.append(step)
            opacity = torch.sigmoid(system.surfels.params["opacity_logits"].detach())
            assert bool((opacity <= 0.01 + 1e-6).all()) and (step != 300 or float(before.max()) > 0.5)
            assert torch.allclose(opacity, before.clamp(max=0.01), atol=1e-6)  # lower ones unchanged
            moments = system.optimizer.state[system.surfels.params["opacity_logits"]]
            assert float(moments["exp_avg"].abs().sum()) == 0.0 and float(moments["exp_avg_sq"].abs().sum()) == 0.0
            # the other groups' moments are untouched
            assert float(system.optimizer.state[system.surfels.params["means"]]["exp_avg"].abs().sum()) > 0
    assert resets_seen == [300, 600] and state.resets == 2
    # Densification pauses for 100 steps after each reset (the reset step densifies first).
    assert densify_steps == list(range(60, 301, 10)) + list(range(400, 601, 10)) + [700]
    assert system.surfels.n == 3
    # After densify_until nothing more happens.
    means2d = torch.zeros(6, 2, requires_grad=True)
    means2d.grad = torch.full((6, 2), 1e-5)
    assert strategy.step_post_backward(system.surfels, system.optimizer, state, schedule.events(1500),
                                       _info(system, means2d), system.extent,
                                       lambda: system.compose(torch.arange(2))).scalars() == {}


def test_off_mode_and_bad_config() -> None:
    events = _schedule(DensityConfig(mode="off"), 3000).events(60)
    assert not (events.gather or events.densify or events.opacity_reset)
    with pytest.raises(ConfigError):
        DensityStrategy(DensityConfig(mode="bogus"), seed=0)


def test_the_clock_starts_when_the_model_releases_the_shape() -> None:
    means = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
    surfels = make_surfels(means, torch.full((3, 2), 0.02), torch.tensor([0.9, 0.5, 0.6]))
    system = FakeSystem(surfels, *_identity_poses(2), camera(), extent=1.0)
    config = DensityConfig(prune_opacity=0.0)
    # shape released at step 400 of 3400: ADC's 3000 steps are scaled to (50, 1500, 10, 300)
    schedule = _schedule(config, max_steps=3400, shape_start_fraction=400 / 3400)
    assert schedule.shape_start_step == 400
    strategy = DensityStrategy(config, seed=0)
    state = strategy.initialize_state(system.surfels.n)
    resets = []
    for step in range(1, 1101):
        _adam_step_with_row_gradients(system)
        means2d = torch.zeros(6, 2, requires_grad=True)
        means2d.grad = torch.full((6, 2), 1e-5)
        change = strategy.step_post_backward(system.surfels, system.optimizer, state, schedule.events(step),
                                             _info(system, means2d), system.extent,
                                             lambda: system.compose(torch.arange(2)))
        if step < 400:
            assert change.scalars() == {}
        if change.opacity_reset:
            resets.append(step)
    assert resets == [700, 1000]


def test_the_state_round_trips_through_a_checkpoint_dict() -> None:
    state = DensityStrategy(DensityConfig(), seed=3).initialize_state(4)
    state.grad_sum += 1.0
    state.resets, state.densifications = 2, 5
    torch.randn(3, generator=state.generator)
    again = DensityState.from_dict(state.to_dict())
    assert torch.equal(again.grad_sum, state.grad_sum) and (again.resets, again.densifications) == (2, 5)
    # the split children's generator continues where it was
    assert torch.equal(torch.randn(4, generator=again.generator), torch.randn(4, generator=state.generator))


def test_render_info_is_checked_before_it_is_read() -> None:
    from moomins.strategy.density import _check_info

    means2d = torch.zeros(6, 2, requires_grad=True)
    info = RenderInfo(means2d, torch.ones(6, dtype=torch.bool), torch.arange(3).repeat(2), 3, camera(), 64, 64)
    assert _check_info(info, 3) is False  # no backward yet: nothing to gather
    means2d.grad = torch.zeros(6, 2)
    assert _check_info(info, 3) is True
    with pytest.raises(AssertionError, match="canonical surfels"):
        _check_info(info, 4)
    with pytest.raises(AssertionError, match="visible"):
        _check_info(RenderInfo(means2d, torch.ones(5, dtype=torch.bool), torch.arange(3).repeat(2), 3, camera(),
                               64, 64), 3)
