"""Robust instance removal: sigma_r, exactly the outliers, the 20 % cap over the whole run."""

from __future__ import annotations

import numpy as np
import torch

from moomins.configs.callbacks import RemovalConfig
from moomins.configs.store import to_schema
from moomins.models.poses import InstancePoses
from moomins.schedule import fraction_steps
from moomins.strategy.removal import RemovalState, RemovalStrategy, per_instance_errors, robust_sigma, select_removals


def test_robust_sigma_is_median_over_0_6745() -> None:
    assert abs(robust_sigma(np.array([1.0, 2.0, 3.0, np.nan])) - 2.0 / 0.6745) < 1e-12


def test_select_removes_exactly_the_outliers_worst_first() -> None:
    # 20 instances, errors around 0.1; sigma_r = median / 0.6745 = 0.1483, threshold 0.2965.
    errors = np.full(20, 0.1)
    errors[:10] = 0.09
    errors[[3, 11, 17]] = [0.5, 0.31, 0.29]  # 0.29 is just under the threshold
    decision = select_removals(errors, np.ones(20, bool), n_total=20, n_removed=0, threshold_sigma=2.0,
                               max_fraction=0.2)
    assert abs(decision.sigma_r - np.median(errors) / 0.6745) < 1e-12
    assert decision.outliers == [3, 11]
    assert decision.removed == [3, 11]


def test_cap_limits_removal_to_twenty_percent_of_all_instances() -> None:
    errors = np.full(10, 0.1)
    errors[[1, 4, 7]] = [0.9, 0.7, 0.8]
    decision = select_removals(errors, np.ones(10, bool), n_total=10, n_removed=0, threshold_sigma=2.0,
                               max_fraction=0.2)
    assert decision.outliers == [1, 7, 4] and decision.removed == [1, 7]  # cap: 2 of 10, the worst
    # Already 2 removed: nothing more may go.
    assert select_removals(errors, np.ones(10, bool), n_total=10, n_removed=2, threshold_sigma=2.0,
                           max_fraction=0.2).removed == []
    # Inactive (removed) instances are not candidates and do not shift sigma_r.
    candidates = np.ones(10, bool)
    candidates[1] = False
    decision = select_removals(errors, candidates, n_total=10, n_removed=1, threshold_sigma=2.0, max_fraction=0.2)
    assert decision.removed == [7]


def test_per_instance_error_is_the_mean_l1_inside_each_visible_mask() -> None:
    reference = torch.zeros(4, 4, 3)
    estimate = torch.zeros(4, 4, 3)
    estimate[0, :2] = torch.tensor([0.3, 0.3, 0.6])  # instance 0's pixels: L1 0.4 on two of four
    visible = torch.zeros(3, 4, 4, dtype=torch.bool)
    visible[0, :2, :2] = True
    visible[1, 2:, 2:] = True
    errors = per_instance_errors(estimate, reference, visible, torch.tensor([0, 1, 2]))
    assert torch.allclose(errors[:2], torch.tensor([0.2, 0.0]))
    assert torch.isnan(errors[2])  # empty mask


class _Holder:
    def __init__(self, J: int) -> None:
        self.poses = InstancePoses(torch.eye(3).repeat(J, 1, 1), torch.tensor([[0.0, 0.0, 1.0]]).repeat(J, 1))


def test_strategy_removes_permanently_records_errors_and_respects_the_cap_over_checks() -> None:
    J = 10
    calls: list[torch.Tensor] = []
    scripted = [
        torch.tensor([0.1, 0.9, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]),  # removes 1
        torch.tensor([0.1, 5.0, 0.1, 0.1, 0.8, 0.1, 0.1, 0.7, 0.1, 0.1]),  # 4 and 7 are outliers; cap: one more
        torch.tensor([0.1, 0.1, 0.1, 0.9, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]),  # cap reached: none
    ]

    def errors_of(active: torch.Tensor) -> torch.Tensor:
        calls.append(active.clone())
        e = scripted[len(calls) - 1].clone()
        e[~active] = float("nan")  # only active instances are rendered
        return e

    empty = np.zeros((J, 4, 4), bool)
    config = RemovalConfig(at_fractions=[0.5, 0.7, 0.9])
    strategy = RemovalStrategy(config, image=np.zeros((4, 4, 1)), visible=empty, amodal=empty)
    state = strategy.initialize_state()
    assert set(fraction_steps(config, 100)) == {50, 70, 90}
    system = _Holder(J)
    for step in range(1, 101):
        if step in fraction_steps(config, 100):
            strategy.step_post_backward(system.poses, state, step, errors_of(system.poses.active.clone()))
    assert len(calls) == 3
    assert system.poses.active.tolist() == [True, False, True, True, False, True, True, True, True, True]
    assert state.removed == [1, 4]
    assert not bool(calls[1][1]) and not bool(calls[2][4])  # removed ones are never rendered again
    errors = state.errors
    assert errors.shape == (J,) and abs(errors[1] - 0.9) < 1e-6 and abs(errors[4] - 0.8) < 1e-6
    assert abs(errors[3] - 0.9) < 1e-6 and abs(errors[0] - 0.1) < 1e-6
    assert [len(d.removed) for _, d in state.decisions] == [1, 1, 0]
    # the state survives a checkpoint (plain numbers only)
    again = RemovalState.from_dict(state.to_dict())
    assert again.removed == [1, 4] and np.array_equal(again.errors, errors, equal_nan=True)
    assert [d.removed for _, d in again.decisions] == [d.removed for _, d in state.decisions]


def test_an_outlier_the_pose_recovery_fixes_is_kept() -> None:
    J = 10
    empty = np.zeros((J, 4, 4), bool)
    strategy = RemovalStrategy(RemovalConfig(), image=np.zeros((4, 4, 1)), visible=empty, amodal=empty)
    state, holder = strategy.initialize_state(), _Holder(J)
    errors = torch.full((J,), 0.1)
    errors[[2, 6]] = torch.tensor([0.9, 0.8])
    tried: list[int] = []

    def recover(j: int) -> bool:
        tried.append(j)
        return j == 2  # a better pose was found for instance 2 only

    decision = strategy.step_post_backward(holder.poses, state, 5, errors, recover)
    assert tried == [2, 6] and decision.recovered == [2] and decision.removed == [6]
    assert bool(holder.poses.active[2]) and not bool(holder.poses.active[6]) and state.removed == [6]
    assert RemovalState.from_dict(state.to_dict()).decisions[0][1].recovered == [2]


def test_config_and_steps() -> None:
    cfg = to_schema({"at_fractions": [0.5, 1.0], "steps": [7], "threshold_sigma": 3}, RemovalConfig,
                    "callbacks.instance_removal")
    assert set(fraction_steps(cfg, 200)) == {7, 100, 200} and cfg.threshold_sigma == 3
    try:
        to_schema({"treshold": 2}, RemovalConfig, "callbacks.instance_removal")
    except Exception as error:  # noqa: BLE001
        assert "unknown keys" in str(error)
    else:
        raise AssertionError("an unknown key must be rejected")


def test_instance_errors_mask_like_training_and_evaluate_active_instances_only() -> None:
    from types import SimpleNamespace

    H = W = 8
    image = torch.full((H, W, 1), 0.5)
    visible = torch.zeros(3, H, W, dtype=torch.bool)
    visible[0, :4, :4] = True
    visible[1, :4, 4:] = True
    visible[2, 4:, :] = True
    amodal = visible.clone()
    c_pre = torch.full((H, W, 1), 0.5)
    c_pre[:4, 4:] = 0.9  # instance 1 rendered wrongly (L1 0.4)
    alpha = torch.ones(H, W, 1)
    rendered: list[torch.Tensor] = []

    def render(kept_index: torch.Tensor):  # noqa: ANN202
        rendered.append(kept_index)
        return c_pre, SimpleNamespace(alpha=alpha)

    strategy = RemovalStrategy(RemovalConfig(), image.numpy(), visible.numpy(), amodal.numpy())
    active = torch.tensor([True, True, False])
    errors = strategy.instance_errors(render, active)
    assert rendered[0].tolist() == [0, 1]
    assert torch.allclose(errors[:2], torch.tensor([0.0, 0.4]), atol=1e-6) and torch.isnan(errors[2])
