"""A run sized by a time budget: ``trainer.time_budget_s=SECONDS`` sets ``trainer.max_steps`` once,
at the start, from a step time measured on this machine.

Every schedule of a run (rates, phases, density control, removal checks) is laid out over
``trainer.max_steps``, so a budget cannot end a run early without changing what the run is. The
step count is therefore planned before the first step and never changed afterwards:

1. the run's phases as its schedule lays them out (:func:`run_phases`): the blurred coarse
   phase, the sharp steps while the shape is held, the rest with the shape free. A probe
   (:func:`measure_step_seconds`) times a few real ``Trainer.fit`` steps of a throw-away copy of
   the run's system in each (poses free, specular shading, every loss term on), the free phase at
   the initial surfel count and at density control's cap (``callbacks.adc.max_surfels``). Why phases: a blurred step compares every pixel and cost 4-5x a sharp one on 8
   dice at 640x480 (600 against 135 ms), and one probe of the late step planned a run 2x too long;
2. :func:`predicted_seconds` adds up the steps of the schedule at their phases' seconds; in the
   free phase the object grows at each densification of the schedule (``GROWTH_PER_DENSIFY``, up
   to the cap) and a step's seconds follow the count between the free phase's two probes (at the
   initial count and at the cap). Why: a slowly growing object (model=unscaled) planned at the cap
   used 28 % of its budget (809 steps at 0.519 s planned, 118 s taken, 40 dice at 640x480);
3. ``max_steps`` = the most steps whose predicted seconds fit the budget (a search over the length,
   as the schedule scales with it), written to ``RUN/time_budget.json``
   and into the folder's saved config (``.hydra/config.yaml``), so ``resume=RUN`` repeats exactly
   that schedule and a run stays deterministic for its seed: the probe leaves the random state as
   it found it (:func:`preserved_random_state`), and a planned run equals the same run with
   ``trainer.max_steps`` set to the planned count (tested).

The budget covers the optimisation steps only. Loading, initialisation, the probe itself and the
initial and final mesh evaluations come on top (each is timed in ``metrics.json``'s ``timings``);
the occasional events the probe does not repeat (removal checks, depth search, pose recovery)
make the real run a little longer than planned: ``metrics.json``'s ``time_budget`` gives the
plan beside the seconds the optimisation took.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import random
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator, Optional

import lightning as L
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from moomins.errors import ConfigError
from moomins.init.base import Initialisation
from moomins.run_folder import record_steps, write_json
from moomins.scene import MultiInstanceScene

log = logging.getLogger("moomins")

PLAN_FILE = "time_budget.json"
PROBE_WARMUP_STEPS = 2  # the first steps build caches and the rasterizer's buffers
PROBE_STEPS = 4  # timed steps per surfel count (their median)
# How much density control grows the object at one densification, for the plan (the cap bounds
# it): measured 15-45 % per densification (8 dice: 2000 -> 2662 -> 3567 -> 4532 -> 6107 -> 7503 ->
# 8877 under model=unscaled; 40 dice 2000 -> 8 511 in 10; the demo 2000 -> 13 062 in 5).
GROWTH_PER_DENSIFY = 0.35
# Every probe step a late step of its phase: poses free, specular shading, every loss term.
PROBE_OVERRIDES = {
    "model.pose_start_fraction": 0.0, "model.diffuse_warmup_steps": 0,
    "model.loss.start.normal": 0, "model.loss.start.distortion": 0,
    # no opacity pruning: split surfels of a low-opacity sphere fall below the threshold at once,
    # and the probe would not time the count asked for
    "callbacks.adc.prune_opacity": 0.0,
    "callbacks.instance_removal.enabled": False, "callbacks.depth_search.enabled": False,
    "callbacks.pose_recovery.enabled": False,
}


@dataclass
class TimeBudgetPlan:
    """What ``trainer.time_budget_s`` decided at the start of a run (``RUN/time_budget.json``)."""

    budget_s: float
    # phase -> {"fraction" of the run, "surfels", "step_s"; the free phase also "step_s_initial"}
    phases: dict[str, dict[str, float]]
    planned_step_s: float
    max_steps: int
    probe_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, payload: dict[str, Any]) -> "TimeBudgetPlan":
        return cls(**{key: payload[key] for key in cls.__dataclass_fields__})


@dataclass(frozen=True)
class ProbePhase:
    """A part of the run whose steps cost alike: its fraction of the run, the overrides that make
    every probe step one of its steps, and the surfel count it is timed at."""

    name: str
    fraction: float
    overrides: dict[str, Any]
    surfels: int


def run_phases(model: Any, density_on: bool, initial: int, cap: int) -> list[ProbePhase]:
    """The run's phases as the schedule lays them out (fractions of the run):

    * ``coarse``: the blurred coarse-to-fine phase (the blurred images and masks are compared on
      every pixel: 4-5x a sharp step, measured on 8 dice at 640x480), at the initial count;
    * ``held``: sharp steps while the surfels' shape is held (``shape_start_fraction``), initial count;
    * ``free``: the rest, timed at density control's cap (and, by :func:`make_plan`, at the initial
      count: :func:`predicted_seconds` follows the object's growth between the two).
    """
    c2f = model.coarse_to_fine
    coarse = float(c2f.until_fraction) if float(c2f.sigma_rel) > 0 else 0.0
    shape = float(model.shape_start_fraction)
    free_surfels = max(initial, cap) if density_on else initial
    phases = [
        ProbePhase("coarse", coarse, {"model.coarse_to_fine.until_fraction": 1.0,
                                      "model.shape_start_fraction": 1.0 if shape >= coarse else 0.0}, initial),
        ProbePhase("held", max(shape - coarse, 0.0), {"model.coarse_to_fine.until_fraction": 0.0,
                                                      "model.shape_start_fraction": 1.0}, initial),
        ProbePhase("free", max(1.0 - max(shape, coarse), 0.0), {"model.coarse_to_fine.until_fraction": 0.0,
                                                                 "model.shape_start_fraction": 0.0}, free_surfels),
    ]
    return [phase for phase in phases if phase.fraction > 0.0]


def _grow_by_splitting(system: Any, count: int, seed: int) -> None:
    """Split random surfels (density control's split) until the canonical set has ``count``."""
    from moomins.models import optim_ops

    generator = torch.Generator().manual_seed(seed + 97)
    while system.surfels.n < count:
        n = system.surfels.n
        chosen = torch.randperm(n, generator=generator)[:min(n, count - n)]
        mask = torch.zeros(n, dtype=torch.bool)
        mask[chosen] = True
        optim_ops.split(system.surfels, None, mask, generator=generator)
    if system.density is not None:
        system.density_state = system.density.initialize_state(system.surfels.n)


@contextlib.contextmanager
def preserved_random_state() -> Iterator[None]:
    """Python's, NumPy's and torch's global generators as they were before the block."""
    python_state, numpy_state = random.getstate(), np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        try:
            yield
        finally:
            random.setstate(python_state)
            np.random.set_state(numpy_state)


class _StepClock(L.Callback):
    """Wall time from one training batch's end to the next."""

    def __init__(self) -> None:
        self.ends: list[float] = []

    def on_train_batch_end(self, *args: Any, **kwargs: Any) -> None:
        self.ends.append(time.perf_counter())


def probe_config(cfg: DictConfig, surfels: int, steps: int, phase: dict[str, Any]) -> DictConfig:
    """``cfg`` for a probe of ``steps`` steps at ``surfels`` surfels, every step one of the phase
    whose overrides ``phase`` holds (:class:`ProbePhase`)."""
    probe = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    for key, value in {**PROBE_OVERRIDES, **phase,
                       "callbacks.adc.max_surfels": int(surfels), "trainer.max_steps": int(steps)}.items():
        if OmegaConf.select(probe, key, default="__absent__") != "__absent__":
            OmegaConf.update(probe, key, value, merge=False)
    return probe


def measure_step_seconds(cfg: DictConfig, scene: MultiInstanceScene, init: Initialisation, surfels: int,
                         phase: dict[str, Any], steps: int = PROBE_STEPS,
                         warmup: int = PROBE_WARMUP_STEPS) -> float:
    """Median wall seconds of a training step of ``cfg``'s system grown to ``surfels`` surfels, in
    ``phase`` (:func:`probe_config`): a real ``Trainer.fit`` of ``warmup + steps`` steps on a
    throw-away copy; nothing of the run's own state is touched."""
    from moomins.build import build_datamodule, build_system

    probe = probe_config(cfg, surfels, warmup + steps + 1, phase)
    system = build_system(probe, scene, init)
    _grow_by_splitting(system, surfels, int(cfg.seed))
    datamodule = build_datamodule(probe, scene, system)
    clock = _StepClock()
    trainer = L.Trainer(max_steps=warmup + steps + 1, accelerator=str(cfg.trainer.accelerator),
                        devices=cfg.trainer.devices, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, callbacks=[clock],
                        num_sanity_val_steps=0, limit_val_batches=0)
    trainer.fit(system, datamodule=datamodule)
    gaps = [b - a for a, b in zip(clock.ends[warmup:], clock.ends[warmup + 1:])]
    return float(statistics.median(gaps))


def predicted_seconds(schedule: Any, phases: dict[str, dict[str, float]], initial: int, cap: int,
                      growth: float = GROWTH_PER_DENSIFY) -> float:
    """The seconds of the optimisation steps of ``schedule``: each step at its phase's measured
    seconds; in the ``free`` phase the surfel count starts at ``initial``, grows by ``growth`` at
    each of the schedule's densifications up to ``cap``, and a step's seconds are interpolated
    linearly in the count between the probes at ``initial`` and at ``cap``."""
    def seconds(name: str) -> float:
        return float(phases[name]["step_s"]) if name in phases else 0.0

    coarse_until = schedule.blur_until_step if schedule.blur_start_px > 0 else 0
    shape_start = max(schedule.shape_start_step, coarse_until)
    total = seconds("coarse") * min(coarse_until, schedule.max_steps)
    total += seconds("held") * max(min(shape_start, schedule.max_steps) - coarse_until, 0)
    free = phases.get("free")
    if free is None:
        return total
    low, high = float(free.get("step_s_initial", free["step_s"])), float(free["step_s"])
    count, span = float(initial), max(cap - initial, 1)
    for step in range(shape_start, schedule.max_steps):
        total += low + (high - low) * min(max((count - initial) / span, 0.0), 1.0)
        if schedule.events(step + 1).densify:
            count = min(float(cap), count * (1.0 + growth))
    return total


def steps_for_budget(budget_s: float, step_s: float) -> int:
    """The whole steps that fit in ``budget_s`` at ``step_s`` each; ConfigError when not one does."""
    steps = int(math.floor(float(budget_s) / float(step_s)))
    if steps < 1:
        raise ConfigError(f"trainer.time_budget_s={budget_s:g} is shorter than one training step here "
                          f"({step_s:.3f} s); fix: a larger trainer.time_budget_s, or trainer.time_budget_s=null "
                          f"and trainer.max_steps=N")
    return steps


def read_plan(run_dir: Path) -> Optional[TimeBudgetPlan]:
    """The plan saved in ``run_dir`` (None when there is none)."""
    path = Path(run_dir) / PLAN_FILE
    if not path.is_file():
        return None
    try:
        return TimeBudgetPlan.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: not a time-budget plan ({exc}); remove the run folder or start the run again "
                          f"with overwrite=true") from None


def make_plan(cfg: DictConfig, scene: MultiInstanceScene, init: Initialisation) -> TimeBudgetPlan:
    """Probe the step time of each of the run's phases (:func:`run_phases`; the free phase at the
    initial count and at the cap); the most steps whose :func:`predicted_seconds` fit the budget."""
    from moomins.build import build_schedule, build_surfels, callbacks_config, model_config

    started = time.perf_counter()
    model, callbacks = model_config(cfg), callbacks_config(cfg)
    initial = build_surfels(init, model.surfels, scene.channels, int(cfg.seed)).n
    density_on = str(cfg.callbacks.adc.mode) != "off"
    cap = max(initial, int(cfg.callbacks.adc.max_surfels)) if density_on else initial
    timed: dict[str, dict[str, float]] = {}
    for phase in run_phases(model, density_on, initial, cap):
        timed[phase.name] = {"fraction": round(phase.fraction, 4), "surfels": phase.surfels,
                             "step_s": round(measure_step_seconds(cfg, scene, init, phase.surfels, phase.overrides), 5)}
        if phase.name == "free" and phase.surfels != initial:
            timed[phase.name]["step_s_initial"] = round(
                measure_step_seconds(cfg, scene, init, initial, phase.overrides), 5)
    budget = float(cfg.trainer.time_budget_s)

    def fits(steps: int) -> bool:
        schedule = build_schedule(model, callbacks, steps, scene)
        return predicted_seconds(schedule, timed, initial, cap) <= budget

    fastest = min(min(p["step_s"], p.get("step_s_initial", p["step_s"])) for p in timed.values())
    low, high = 0, max(int(budget / max(fastest, 1e-6)), 1)  # high steps cannot all fit
    while low < high:  # the schedule scales with its length, so search the length itself
        middle = (low + high + 1) // 2
        low, high = (middle, high) if fits(middle) else (low, middle - 1)
    if low < 1:  # not one step fits: the one error with the fix
        steps_for_budget(budget, predicted_seconds(build_schedule(model, callbacks, 1, scene), timed, initial, cap))
    schedule = build_schedule(model, callbacks, max(low, 1), scene)
    step_s = predicted_seconds(schedule, timed, initial, cap) / max(low, 1)
    return TimeBudgetPlan(budget_s=budget, phases=timed, planned_step_s=round(step_s, 5), max_steps=max(low, 1),
                          probe_s=round(time.perf_counter() - started, 2))


def plan_run(cfg: DictConfig, scene: MultiInstanceScene, init: Initialisation,
             run_dir: Path) -> Optional[TimeBudgetPlan]:
    """With ``trainer.time_budget_s`` set: the run's plan, and ``cfg.trainer.max_steps`` set to it.

    A resumed run (``resume=RUN``) reads the plan its start saved and keeps its (possibly grown)
    ``trainer.max_steps``; a new run probes, saves ``RUN/time_budget.json`` and records the steps
    in the folder's saved config. None without a budget."""
    if cfg.trainer.get("time_budget_s") is None:
        return None
    run_dir = Path(run_dir)
    if cfg.get("resume"):
        plan = read_plan(run_dir)
        if plan is not None:
            log.info("trainer.time_budget_s=%g: resumed with the plan of the run's start (%s): %d steps",
                     plan.budget_s, run_dir / PLAN_FILE, int(cfg.trainer.max_steps))
            return plan
    # the probe draws from the global generators: the run goes on from their state before it
    with preserved_random_state():
        plan = make_plan(cfg, scene, init)
    with open_dict(cfg):
        cfg.trainer.max_steps = plan.max_steps
    write_json(run_dir / PLAN_FILE, plan.to_dict())
    record_steps(run_dir, plan.max_steps)
    log.info("trainer.time_budget_s=%g: a step takes %s here, %.3f s planned -> trainer.max_steps=%d (probe "
             "%.1f s; saved in %s)", plan.budget_s,
             ", ".join(f"{name} ({p['fraction']:.0%} of the run, {p['surfels']:.0f} surfels) {p['step_s']:.3f} s"
                       for name, p in plan.phases.items()), plan.planned_step_s, plan.max_steps, plan.probe_s,
             run_dir / PLAN_FILE)
    return plan


__all__ = ["TimeBudgetPlan", "ProbePhase", "run_phases", "plan_run", "make_plan", "read_plan", "measure_step_seconds",
           "predicted_seconds", "steps_for_budget", "GROWTH_PER_DENSIFY", "probe_config", "preserved_random_state",
           "PLAN_FILE"]
