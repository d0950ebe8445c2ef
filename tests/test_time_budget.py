"""``trainer.time_budget_s``: the step count planned once from a measured step, saved with the run,
repeated on resume, and a planned run equal to the same run with that ``trainer.max_steps``."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from moomins import time_budget
from moomins.datamodules.readers import load_scene
from moomins.errors import ConfigError
from moomins.pipeline import train_scene
from tests.conftest import compose_config
from tests.lifecycle.runs import small_run, train


def test_the_plan_adds_up_the_phases_of_the_schedule_and_the_growth_of_the_object() -> None:
    from moomins.configs.model import CoarseToFineConfig, ModelConfig

    staged = ModelConfig(coarse_to_fine=CoarseToFineConfig(sigma_rel=0.15, until_fraction=0.1),
                         shape_start_fraction=0.6)
    phases = time_budget.run_phases(staged, density_on=True, initial=2000, cap=20000)
    assert [(p.name, p.fraction, p.surfels) for p in phases] == [("coarse", 0.1, 2000), ("held", 0.5, 2000),
                                                                  ("free", 0.4, 20000)]
    assert phases[0].overrides["model.shape_start_fraction"] == 1.0  # the coarse phase holds the shape too
    paper = ModelConfig(coarse_to_fine=CoarseToFineConfig(sigma_rel=0.0), shape_start_fraction=0.0)
    assert [(p.name, p.fraction, p.surfels) for p in time_budget.run_phases(paper, False, 2000, 20000)] == \
        [("free", 1.0, 2000)]
    # the staged schedule of 1000 steps: 100 coarse, 500 held, 400 free with the object growing
    from moomins.configs.callbacks import DensityConfig, RemovalConfig
    from moomins.schedule import Schedule

    schedule = Schedule.build(staged, DensityConfig(), RemovalConfig(enabled=False), 1000, 40.0)
    timed = {"coarse": {"step_s": 0.6}, "held": {"step_s": 0.1}, "free": {"step_s": 0.3, "step_s_initial": 0.1}}
    densify = [k for k in range(600, 1000) if schedule.events(k + 1).densify]
    count, expected = 2000.0, 100 * 0.6 + 500 * 0.1
    for k in range(600, 1000):
        expected += 0.1 + 0.2 * (count - 2000) / 18000
        count = min(20000.0, count * 1.35) if k in densify else count
    assert densify and time_budget.predicted_seconds(schedule, timed, 2000, 20000) == pytest.approx(expected)
    # without growth every free step costs the initial count's seconds
    flat = Schedule.build(paper, DensityConfig(mode="off"), RemovalConfig(enabled=False), 500, 40.0)
    assert time_budget.predicted_seconds(flat, {"free": {"step_s": 0.2}}, 2000, 2000) == pytest.approx(100.0)
    assert time_budget.steps_for_budget(10.0, 0.3) == 33
    with pytest.raises(ConfigError, match="trainer.time_budget_s=0.1 is shorter than one training step"):
        time_budget.steps_for_budget(0.1, 0.3)


def test_the_probe_leaves_the_global_generators_as_it_found_them() -> None:
    random.seed(3), np.random.seed(3), torch.manual_seed(3)
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    random.seed(3), np.random.seed(3), torch.manual_seed(3)
    with time_budget.preserved_random_state():
        random.random(), np.random.rand(5), torch.rand(7)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected


def _outputs(run: Path) -> tuple[dict, dict]:
    return json.loads((run / "poses.json").read_text()), json.loads((run / "metrics.json").read_text())


def test_a_budgeted_run_is_the_run_of_its_planned_steps(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    overrides = small_run(tiny_die_scene_dir, 3, "trainer.log_every_n_steps=1")
    cfg = compose_config([*overrides, "trainer.time_budget_s=1.5"])
    train_scene(cfg, load_scene(cfg.data), tmp_path / "budget")
    plan = time_budget.read_plan(tmp_path / "budget")
    poses, metrics = _outputs(tmp_path / "budget")
    assert plan is not None and plan.max_steps >= 1 and metrics["steps"] == plan.max_steps
    # model=moomins: blurred for its first 30 %, shape free from the start (at density control's cap)
    assert {name: (p["fraction"], p["surfels"]) for name, p in plan.phases.items()} == \
        {"coarse": (0.3, 100), "free": (0.7, 20000)}
    from moomins.build import build_schedule, callbacks_config, model_config

    def predicted(steps: int) -> float:
        schedule = build_schedule(model_config(cfg), callbacks_config(cfg), steps, load_scene(cfg.data))
        return time_budget.predicted_seconds(schedule, plan.phases, 100, 20000)

    assert predicted(plan.max_steps) <= 1.5 < predicted(plan.max_steps + 1)  # the most steps that fit
    assert plan.phases["free"]["step_s_initial"] > 0  # the free phase probed at both counts
    assert metrics["time_budget"]["max_steps"] == plan.max_steps and metrics["time_budget"]["optimisation_s"] > 0
    assert "time_budget_probe" in metrics["timings"]

    same = compose_config([*overrides[:-1], f"trainer.max_steps={plan.max_steps}"])
    train_scene(same, load_scene(same.data), tmp_path / "steps")
    poses_steps, metrics_steps = _outputs(tmp_path / "steps")
    assert metrics_steps["time_budget"] is None
    assert poses == poses_steps  # the probe changed nothing of the run: same draws, same steps
    assert metrics["final"]["mre_deg"] == metrics_steps["final"]["mre_deg"]


def test_the_plan_is_saved_in_the_run_config_and_a_resume_repeats_it(tiny_die_scene_dir: Path, tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    run = tmp_path / "run"
    done = train(*small_run(tiny_die_scene_dir, 3), "trainer.time_budget_s=1", "callbacks.adc.mode=off",
                 f"hydra.run.dir={run}")
    assert done.returncode == 0, done.stderr[-3000:]
    plan = time_budget.read_plan(run)
    assert plan is not None and {p["surfels"] for p in plan.phases.values()} == {100}  # no growth: one count
    saved = OmegaConf.load(run / ".hydra" / "config.yaml")
    assert saved.trainer.max_steps == plan.max_steps == json.loads((run / "metrics.json").read_text())["steps"]

    # resuming reads the plan of the start and never probes again
    def no_probe(*args: object) -> None:
        raise AssertionError("a resumed run probed the step time again")

    monkeypatch.setattr(time_budget, "make_plan", no_probe)
    cfg = OmegaConf.merge(saved, {"resume": str(run)})
    assert time_budget.plan_run(cfg, None, None, run) == plan  # type: ignore[arg-type]
    assert cfg.trainer.max_steps == plan.max_steps


def test_a_budget_below_one_step_is_refused_before_training(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    done = train(*small_run(tiny_die_scene_dir, 3), "trainer.time_budget_s=0.000001", f"hydra.run.dir={tmp_path / 'r'}")
    assert done.returncode == 2, done.stderr[-3000:]
    assert "trainer.time_budget_s=1e-06 is shorter than one training step" in done.stderr
    assert not (tmp_path / "r" / "metrics.json").exists()
