"""The LightningModule and the run pipeline: gradients, a real Trainer.fit, pose recovery."""

from __future__ import annotations

import json
import math
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from moomins.build import build_system
from moomins.configs.callbacks import DensityConfig, RemovalConfig
from moomins.configs.model import ModelConfig
from moomins.datamodules.multi_instance import InstanceDropoutDataset
from moomins.datamodules.readers import load_scene
from moomins.geometry import random_rotations_exact_angle, rotation_angle_deg
from moomins.losses import photometric_loss
from moomins.masking import masked_render
from moomins.models.illumination import Illumination
from moomins.models.initialisers import sphere_surfels
from moomins.models.poses import InstancePoses
from moomins.models.system import MooMInsSystem
from moomins.pipeline import train_scene
from moomins.registry import INITIALISERS
from moomins.schedule import Schedule
from tests.conftest import compose_config

BACKEND = "torch"


def _cfg(scene_dir: Path, steps: int, *extra: str):  # noqa: ANN202
    return compose_config([
        "data=bop", f"data.scene_dir={scene_dir}", f"trainer.max_steps={steps}", f"rasterizer={BACKEND}",
        "model.surfels.count=400", "trainer.enable_progress_bar=false", *extra,
    ])


def test_gradients_reach_surfels_poses_and_light_only(tiny_die_scene_dir: Path) -> None:
    cfg = _cfg(tiny_die_scene_dir, 10)
    scene = load_scene(cfg.data)
    system = build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
    item = InstanceDropoutDataset(scene, steps=10, instance_dropout=0.0, background="random", seed=0,
                                  mask_band_px=0)[0]
    rendered = system.render(item.kept_index, dropout=True, diffuse_only=False)
    out = rendered.raster
    estimate = masked_render(rendered.image(), out.alpha, item.m_diff_kept, item.m_v_drop, item.background)
    assert torch.equal(item.render(rendered.image(), out.alpha), estimate)  # the targets' own masked render
    photometric_loss(estimate, item.target, 0.2).backward()
    for name, p in system.surfels.params.items():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    assert float(system.poses.rot6d.grad.abs().sum()) > 0 and float(system.poses.trans.grad.abs().sum()) > 0
    light = [p for g in system.illumination.param_groups() for p in g["params"]]
    assert light and any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in light)
    # Everything with a gradient is one of those three parts; the camera and G_multi are not
    # parameters at all.
    learnable = {id(p) for p in list(system.surfels.parameters()) + list(system.poses.parameters()) + light}
    assert all(id(p) in learnable for p in system.parameters() if p.grad is not None)
    assert not system.K.requires_grad and rendered.scene.means.grad_fn is not None


def _events(run_dir: Path, tag: str) -> list[float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = list(run_dir.rglob("events.out.tfevents.*"))
    assert files, "no TensorBoard events written"
    values: list[tuple[int, float]] = []
    for f in files:
        acc = EventAccumulator(str(f))
        acc.Reload()
        if tag in acc.Tags()["scalars"]:
            values += [(e.step, e.value) for e in acc.Scalars(tag)]
    return [v for _, v in sorted(values)]


def test_fit_lowers_the_loss_and_writes_every_output(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    cfg = _cfg(tiny_die_scene_dir, 30, "trainer.log_every_n_steps=1", "model.gaussian_dropout=0.0",
               "model.instance_dropout=0.0", "model.background=black",
               # a fixed target: the coarse-to-fine blur would raise the loss as it fades
               "model.coarse_to_fine.sigma_rel=0")
    scene = load_scene(cfg.data)
    summary = train_scene(cfg, scene, tmp_path)
    for name in ("poses.json", "canonical.ply", "metrics.json", "renders/render.png", "renders/overlay.png"):
        assert (tmp_path / name).is_file(), name
    assert not (tmp_path / "RUNNING").exists()
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["status"] == "finished" and metrics["steps"] == 30 and metrics["units"] == "mm"
    for stage in ("init", "final"):
        assert set(metrics[stage]) >= {"mre_deg", "mte", "chamfer"}
        assert metrics[stage]["mre_deg"] is not None and math.isfinite(metrics[stage]["mre_deg"])
    assert len(metrics["instances"]) == scene.J and summary["steps"] == 30
    # the time of each stage; the mesh evaluation is counted apart from the optimisation
    assert {"initialisation", "optimisation", "mesh_init", "mesh_final"} <= set(metrics["timings"])
    assert all(v >= 0 for v in metrics["timings"].values())
    poses = json.loads((tmp_path / "poses.json").read_text())
    assert len(poses) == scene.J and len(poses[0]["cam_R_m2c"]) == 9 and poses[0]["removed"] is False
    losses = _events(tmp_path, "loss/total")
    assert len(losses) >= 20
    assert np.mean(losses[-5:]) < 0.95 * np.mean(losses[:5])


def test_single_instance_pose_recovers_from_five_degrees() -> None:
    """Known textured surfels render the target; the pose alone is optimised from 5 deg off."""
    torch.manual_seed(0)
    surfels = sphere_surfels(radius=20.0, count=600, channels=3)
    with torch.no_grad():  # a texture: colour varies over the sphere so rotation is observable
        d = surfels.params["means"] / 20.0
        surfels.params["albedo"].copy_(0.5 + 0.4 * torch.sin(3.0 * d[:, [0, 1, 2]] + torch.tensor([0.0, 2.0, 4.0])))
        surfels.params["opacity_logits"].fill_(4.0)
    K = torch.tensor([[300.0, 0.0, 47.5], [0.0, 300.0, 47.5], [0.0, 0.0, 1.0]])
    R_gt = random_rotations_exact_angle(1, 30.0, generator=torch.Generator().manual_seed(2)).float()
    t_gt = torch.tensor([[0.0, 0.0, 200.0]])
    light = Illumination(use_far=False, use_near=False)

    config = ModelConfig(gaussian_dropout=0.0)
    schedule = Schedule.build(config, DensityConfig(mode="off"), RemovalConfig(enabled=False), 200, 0.0)

    def make(R: torch.Tensor) -> MooMInsSystem:
        return MooMInsSystem(surfels, InstancePoses(R, t_gt.clone()), light, K, 96, 96,
                             config=config, schedule=schedule, rasterizer=BACKEND, seed=0)

    with torch.no_grad():
        target = make(R_gt).render(torch.tensor([0])).image()
    R0 = random_rotations_exact_angle(1, 5.0, generator=torch.Generator().manual_seed(4)).float() @ R_gt
    system = make(R0)
    optimizer = torch.optim.Adam([system.poses.rot6d, system.poses.trans], lr=3e-3)
    for step in range(200):
        optimizer.zero_grad()
        photometric_loss(system.render(torch.tensor([0])).image(), target, 0.2).backward()
        optimizer.step()
        R, _ = system.poses.matrices()
        error = float(rotation_angle_deg(R[0].detach().double().T @ R_gt[0].double()))
        if error < 0.5:
            break
    assert error < 0.5, f"still {error:.2f} deg off after {step + 1} steps"


def test_the_staged_schedule_moves_only_what_each_phase_allows(tiny_die_scene_dir: Path) -> None:
    """model=staged: translations alone while blurred; the shape waits until shape_start."""
    cfg = _cfg(tiny_die_scene_dir, 100, "model=staged", "model.surfels.count=400")
    scene = load_scene(cfg.data)
    system = build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
    optimizer = system.configure_optimizers()
    system.optimizer_torch = lambda: optimizer  # no Trainer here: the schedule is plain arithmetic
    assert (system.schedule.blur_until_step, system.schedule.shape_start_step) == (10, 60)
    assert system.schedule.blur_start_px > 0 and system.painter is not None  # the albedo is re-painted

    def rates(step: int) -> dict[str, float]:
        system.apply_learning_rates(system.schedule.phase(step))
        return {g["name"]: g["lr"] for g in optimizer.param_groups}

    coarse, posing, joint = rates(5), rates(30), rates(80)
    assert coarse["pose_translation"] > 0 and all(v == 0 for k, v in coarse.items() if k != "pose_translation")
    for name in ("means", "quats", "log_scales", "opacity_logits"):
        assert posing[name] == 0 and joint[name] > 0, name
    assert posing["albedo"] > 0 and posing["pose_rotation"] > 0
    # exponential decay to the staged final rate of 3e-5 (not the paper's 1e-5)
    assert math.isclose(rates(100)["pose_rotation"], 3e-5, rel_tol=1e-9)
    # the paper's schedule: everything moves from the first step
    plain = build_system(_cfg(tiny_die_scene_dir, 100, "model=moomins", "model.coarse_to_fine.sigma_rel=0"), scene,
                         INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
    plain_optimizer = plain.configure_optimizers()
    plain.optimizer_torch = lambda: plain_optimizer
    plain.apply_learning_rates(plain.schedule.phase(0))
    assert all(g["lr"] > 0 for g in plain_optimizer.param_groups)


def test_the_check_render_uses_no_dropout(tiny_die_scene_dir: Path) -> None:
    """Instance removal and image logging compare the photo with a render without Gaussian
    dropout: it draws nothing from the dropout generator and equals render(dropout=False)."""
    cfg = _cfg(tiny_die_scene_dir, 10)
    scene = load_scene(cfg.data)
    system = build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))
    before = system._dropout_generator.get_state()
    c_pre, raster = system.check_render(torch.arange(scene.J), step=5)
    assert torch.equal(system._dropout_generator.get_state(), before)
    with torch.no_grad():
        plain = system.render(torch.arange(scene.J), dropout=False, diffuse_only=system.schedule.phase(5).diffuse_only)
    assert torch.equal(c_pre, plain.image()) and torch.equal(raster.alpha, plain.raster.alpha)


def test_a_run_resumes_from_its_checkpoint_after_the_surfels_grew(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    """ckpt_path=...: surfels (grown by ADC), poses, optimizer and callbacks' state come back;
    the resumed run keeps the first run's Init metrics."""
    # model=moomins: densification from the start (the default holds the shape for 60 % of the run)
    common = ("model=moomins", "callbacks.mesh_eval.enabled=false", "callbacks.image_logging.enabled=false",
              "callbacks.adc.grad_threshold=0.0", "callbacks.instance_removal.enabled=false")
    first = _cfg(tiny_die_scene_dir, 30, *common)  # the scaled schedule densifies at step 10
    scene = load_scene(first.data)
    train_scene(first, scene, tmp_path / "first")
    grown = json.loads((tmp_path / "first" / "metrics.json").read_text())
    assert grown["surfels"] > 400
    checkpoint = next((tmp_path / "first").rglob("*.ckpt"))
    # density control's statistics and the dropout generator are in the checkpoint (plain values)
    saved = torch.load(checkpoint, weights_only=True)["moomins"]
    assert saved["density"]["densifications"] >= 1 and saved["dropout_generator"] is not None
    second = _cfg(tiny_die_scene_dir, 36, *common, f"ckpt_path='{checkpoint}'")
    train_scene(second, scene, tmp_path / "second")
    resumed = json.loads((tmp_path / "second" / "metrics.json").read_text())
    assert resumed["steps"] == 36 and resumed["surfels"] >= grown["surfels"]
    assert resumed["init"]["mre_deg"] == pytest.approx(grown["init"]["mre_deg"])
    # the resumed data stream continues at step 30 (item k is step k's draw)
    from moomins.datamodules.multi_instance import MultiInstanceDataModule

    module = MultiInstanceDataModule(InstanceDropoutDataset(scene, steps=36, instance_dropout=0.6,
                                                            background="random", seed=0, mask_band_px=0))
    module.trainer = types.SimpleNamespace(global_step=30)
    assert [int(item.step) for item in module.train_dataloader()] == list(range(30, 36))
    with pytest.raises(Exception, match="no such checkpoint"):
        train_scene(_cfg(tiny_die_scene_dir, 36, *common, "ckpt_path=/nonexistent.ckpt"), scene, tmp_path / "bad")


def test_the_strategies_state_and_the_dropout_generator_round_trip_through_a_checkpoint(
        tiny_die_scene_dir: Path) -> None:
    cfg = _cfg(tiny_die_scene_dir, 100)
    scene = load_scene(cfg.data)

    def fresh() -> MooMInsSystem:
        return build_system(cfg, scene, INITIALISERS.get("gt_noise")(scene, cfg.init, 0))

    system = fresh()
    system.density_state.grad_sum += 2.0
    system.density_state.densifications = 3
    system.removal_state.errors[1] = 0.25
    system.removal_state.removed.append(1)
    system.compose(torch.arange(scene.J), dropout=True)  # one dropout draw
    checkpoint: dict = {}
    system.on_save_checkpoint(checkpoint)
    restored = fresh()
    restored.on_load_checkpoint(checkpoint)
    assert torch.equal(restored.density_state.grad_sum, system.density_state.grad_sum)
    assert restored.density_state.densifications == 3
    assert restored.removal_state.removed == [1] and restored.removal_state.errors[1] == 0.25
    # the next Gaussian-dropout draw is the one the first system would make
    a = system.compose(torch.arange(scene.J), dropout=True).canonical_index
    b = restored.compose(torch.arange(scene.J), dropout=True).canonical_index
    first_draw = fresh().compose(torch.arange(scene.J), dropout=True).canonical_index
    assert torch.equal(a, b) and not torch.equal(a, first_draw)
