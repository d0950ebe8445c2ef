"""The depth search: cells against brute force, the parabola's vertex, and real renders whose
depths it must recover."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from moomins.build import build_system, typical_instance_size_px
from moomins.configs.callbacks import DepthSearchConfig
from moomins.datamodules.readers import load_scene
from moomins.errors import ConfigError
from moomins.masking import masked_targets
from moomins.registry import INITIALISERS
from moomins.schedule import fraction_steps
from moomins.strategy.depth_search import (
    DepthSearchState,
    DepthSearchStrategy,
    cell_errors,
    instance_cells,
    parabola_minimum,
)
from tests.conftest import compose_config


def test_cells_are_the_nearest_mask_within_the_margin_by_brute_force() -> None:
    rng = np.random.default_rng(0)
    visible = np.zeros((3, 20, 24), bool)
    visible[0, 2:6, 3:8] = True
    visible[1, 10:15, 15:20] = True
    visible[2, 14:18, 2:5] = True
    cells = instance_cells(torch.as_tensor(visible), margin_px=4.0).numpy()
    points = [np.argwhere(visible[j]) for j in range(3)]
    for y, x in rng.integers(0, [20, 24], size=(200, 2)):
        distances = [np.sqrt(((p - [y, x]) ** 2).sum(1)).min() for p in points]
        nearest = int(np.argmin(distances))
        if min(distances) > 4.0:
            assert cells[y, x] == -1
        elif sorted(distances)[1] - min(distances) > 1e-9:  # ties may go either way
            assert cells[y, x] == nearest, (y, x, distances)
    assert (cells[visible[1]] == 1).all()


def test_cell_errors_by_brute_force() -> None:
    torch.manual_seed(0)
    H, W, J = 6, 7, 2
    visible = torch.zeros(J, H, W, dtype=torch.bool)
    visible[0, :3, :3] = True
    visible[1, 3:, 4:] = True
    targets = masked_targets(torch.rand(H, W, 3), visible, visible, torch.ones(J, dtype=torch.bool), torch.zeros(3))
    estimate, alpha = torch.rand(H, W, 3), torch.rand(H, W, 1)
    cells = instance_cells(visible, margin_px=1.5)
    errors = cell_errors(estimate, targets, alpha, cells, J, mask_weight=0.7)
    m_v = visible.any(0).float()
    for j in range(J):
        total, count = 0.0, 0
        for y in range(H):
            for x in range(W):
                if int(cells[y, x]) == j:
                    total += float((estimate[y, x] - targets.target[y, x]).abs().mean())
                    total += 0.7 * abs(float(alpha[y, x, 0]) - float(m_v[y, x]))
                    count += 1
        assert count > 0 and abs(float(errors[j]) - total / count) < 1e-6


def test_parabola_vertex_edges_and_downward_curvature() -> None:
    offsets = torch.linspace(-0.04, 0.04, 9)
    truth = torch.tensor([0.013, -0.027, 0.0])
    errors = (offsets[:, None] - truth[None]) ** 2 + 0.5
    assert torch.allclose(parabola_minimum(offsets, errors), truth, atol=1e-6)
    beyond = (offsets[:, None] - torch.tensor([[0.09]])) ** 2
    assert float(parabola_minimum(offsets, beyond)) == pytest.approx(0.04)  # the best grid point, not beyond
    peaked = -(offsets[:, None] - 0.012) ** 2  # no minimum inside: the best grid point (an edge)
    assert float(parabola_minimum(offsets, peaked)) in (pytest.approx(-0.04), pytest.approx(0.04))


def test_bad_grid_is_refused() -> None:
    empty = np.zeros((1, 4, 4), bool)
    with pytest.raises(ConfigError, match="candidates must be odd"):
        DepthSearchStrategy(DepthSearchConfig(candidates=4), np.zeros((4, 4, 3)), empty, empty, 10.0)
    with pytest.raises(ConfigError, match="span"):
        DepthSearchStrategy(DepthSearchConfig(span=0.7), np.zeros((4, 4, 3)), empty, empty, 10.0)
    assert fraction_steps(DepthSearchConfig(at_fractions=[0.8, 1.0], steps=[3]), 100) == (3, 80, 100)


def test_search_recovers_known_depth_changes_on_real_renders(tiny_die_scene_dir: Path) -> None:
    """The photo and masks are the system's own renders at the GT poses (a self-consistent scene:
    the loss has its minimum exactly there); the search must bring perturbed depths back."""
    cfg = compose_config(["data=bop", f"data.scene_dir={tiny_die_scene_dir}", "init=gt_noise", "init.rot_deg=0",
                          "init.trans=0", "rasterizer=torch", "model.surfels.count=600", "trainer.max_steps=10"])
    scene = load_scene(cfg.data)
    system = build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
    with torch.no_grad():
        system.surfels.params["opacity_logits"].fill_(4.0)  # an opaque object, so that masks are sharp
        J = system.poses.J
        image, raster = system.check_render(torch.arange(J), 0)
        alphas, depths = [], []
        for j in range(J):
            _, alone = system.check_render(torch.tensor([j]), 0)
            alphas.append(alone.alpha[..., 0] > 0.5)
            depths.append(torch.where(alphas[-1], alone.depth[..., 0], torch.full_like(alone.depth[..., 0], 1e9)))
        nearest = torch.stack(depths).argmin(0)
        visible = torch.stack([alphas[j] & (nearest == j) for j in range(J)])
    assert all(int(v.sum()) > 50 for v in visible)
    strategy = DepthSearchStrategy(DepthSearchConfig(), image.numpy(), visible.numpy(), visible.numpy(),
                                   typical_instance_size_px(scene))
    truth = system.poses.trans.detach().clone()
    perturbation = torch.tensor([0.03, -0.02, 0.011, 0.0])[:J]
    with torch.no_grad():
        system.poses.trans.copy_(truth * (1.0 + perturbation)[:, None])
    state = DepthSearchState()
    result = strategy.step_post_backward(system.poses, state, 7, lambda kept: system.check_render(kept, 7))
    ratio = system.poses.trans[:, 2].detach() / truth[:, 2]
    assert torch.all((ratio - 1.0).abs() < 0.004), ratio
    assert torch.all(result.after <= result.before) and float(result.after.sum()) < float(result.before.sum())
    assert state.searches[0][0] == 7 and state.searches[0][1] >= 3
    assert DepthSearchState.from_dict(state.to_dict()) == state
