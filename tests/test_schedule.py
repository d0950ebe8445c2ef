"""The run's schedule: phases (blur, frozen groups, warm-up, loss terms, learning rates) and the
events between steps, from one object that round-trips through a dict."""

from __future__ import annotations

import json
import math

import pytest

from moomins.configs.callbacks import DensityConfig, RemovalConfig
from moomins.configs.model import CoarseToFineConfig, ModelConfig
from moomins.errors import ConfigError
from moomins.schedule import SHAPE_GROUPS, Schedule, exponential_lr


def _staged(max_steps: int = 200) -> Schedule:
    """The demo's staged model: blur with translations only for 10 %, shape held for 60 %."""
    model = ModelConfig(coarse_to_fine=CoarseToFineConfig(until_fraction=0.1, translation_only=True),
                        shape_start_fraction=0.6)
    return Schedule.build(model, DensityConfig(), RemovalConfig(), max_steps, object_px=40.0)


def test_the_paper_schedule_at_its_own_length() -> None:
    schedule = Schedule.build(ModelConfig(coarse_to_fine=CoarseToFineConfig(sigma_rel=0.0)), DensityConfig(),
                              RemovalConfig(), 30000, object_px=40.0)
    first, late = schedule.phase(0), schedule.phase(7000)
    assert first.blur_px == 0.0 and first.diffuse_only and not schedule.phase(700).diffuse_only
    assert first.losses.photometric and first.losses.mask and not first.losses.normal and not first.losses.distortion
    assert late.losses.normal and late.losses.distortion and not schedule.phase(6999).losses.normal
    assert all(first.moves(g) for g in (*SHAPE_GROUPS, "albedo", "pose_rotation", "pose_translation", "light_cubemap"))
    d = schedule.density
    assert (d.offset, d.densify_from, d.densify_until, d.densify_every, d.reset_every) == (0, 500, 15000, 100, 3000)
    assert schedule.removal_steps == (15000, 21000, 27000) and schedule.reinitialise_step == 0


def test_a_short_staged_run_scales_every_step_count() -> None:
    s = _staged(200)
    # 2DGS's step counts x 200 / 30000; fractions of the run
    assert (s.diffuse_until_step, s.loss_starts["normal"], s.loss_starts["distortion"]) == (5, 47, 20)
    assert (s.blur_until_step, s.shape_start_step, s.reinitialise_step) == (20, 120, 20)
    assert s.blur_start_px == pytest.approx(0.15 * 40.0)
    coarse, posing, joint = s.phase(5), s.phase(60), s.phase(150)
    assert coarse.blur_px == pytest.approx(6.0 * (1 - 5 / 20)) and posing.blur_px == 0.0
    assert coarse.moves("pose_translation") and not any(coarse.moves(g) for g in ("pose_rotation", "albedo", "means"))
    assert posing.moves("albedo") and posing.moves("pose_rotation") and not any(posing.moves(g) for g in SHAPE_GROUPS)
    assert all(joint.moves(g) for g in SHAPE_GROUPS)
    # ADC's clock starts at the shape release; its schedule is scaled to the 80 steps that remain
    assert s.density.offset == 120 and s.density.densify_every == 10
    assert s.removal_steps == (100, 140, 180)


def test_events_between_steps() -> None:
    s = _staged(200)
    assert s.events(20).reinitialise and not s.events(0).reinitialise and not s.events(21).reinitialise
    assert [k for k in range(201) if s.events(k).removal_check] == [100, 140, 180]
    assert not s.events(119).gather and s.events(120).gather
    densify = [k for k in range(201) if s.events(k).densify]
    assert densify and densify[0] > 120 and all((k - 120) % s.density.densify_every == 0 for k in densify)
    every = Schedule.build(ModelConfig(), DensityConfig(mode="off"), RemovalConfig(every_n_steps=7, at_fractions=[]),
                           30, 40.0)
    assert every.density is None and not any(every.events(k).gather for k in range(31))
    assert [k for k in range(31) if every.events(k).removal_check] == [7, 14, 21, 28]
    off = Schedule.build(ModelConfig(), DensityConfig(), RemovalConfig(enabled=False), 3000, 40.0)
    assert not any(off.events(k).removal_check for k in range(3001))


def test_learning_rates_decay_and_freeze() -> None:
    s = _staged(200)
    lr = ModelConfig().lr
    expected = exponential_lr(lr.pose_translation, lr.pose_translation_final, 5, 200)
    assert s.learning_rate("pose_translation", s.phase(5), 0.5, 10.0) == expected
    assert s.learning_rate("albedo", s.phase(5), 0.5, 10.0) == 0.0  # the coarse phase
    assert s.learning_rate("albedo", s.phase(60), 0.5, 10.0) == 0.5  # no decay: the initial rate
    assert s.learning_rate("means", s.phase(60), 0.5, 10.0) == 0.0  # the shape is held
    assert s.learning_rate("means", s.phase(200), 0.5, 10.0) == pytest.approx(lr.means_final * 10.0)
    assert math.isclose(s.learning_rate("means", s.phase(120), 0.5, 10.0),
                        math.exp(0.4 * math.log(lr.means * 10.0) + 0.6 * math.log(lr.means_final * 10.0)))


def test_the_schedule_is_plain_data() -> None:
    s = _staged(200)
    again = Schedule.from_dict(json.loads(json.dumps(s.to_dict())))
    assert again == s
    assert [again.events(k) for k in range(201)] == [s.events(k) for k in range(201)]


def test_schedule_scale_must_be_auto_or_a_number() -> None:
    with pytest.raises(ConfigError, match="model.schedule_scale"):
        Schedule.build(ModelConfig(schedule_scale="fast"), DensityConfig(), RemovalConfig(), 100, 40.0)
    explicit = Schedule.build(ModelConfig(schedule_scale=0.1), DensityConfig(), RemovalConfig(), 100, 40.0)
    # ADC follows the model's scale unless it has its own
    assert explicit.diffuse_until_step == 70 and explicit.density.densify_from == 50
    own = Schedule.build(ModelConfig(schedule_scale=0.1), DensityConfig(schedule_scale=0.01), RemovalConfig(),
                         100, 40.0)
    assert own.density.densify_from == 5


def test_an_explicit_scale_of_one_runs_the_first_steps_of_the_reference_schedule() -> None:
    """Rates, phases and density events of a 600-step run at scale 1 are those of the 30k run's
    first 600 steps (the rates' decay too); with "auto" the decay spans the run."""
    model = ModelConfig(schedule_scale=1.0, shape_start_fraction=0.0, pose_start_fraction=0.0,
                        coarse_to_fine=CoarseToFineConfig(sigma_rel=0.0))  # fractions are of the run
    short = Schedule.build(model, DensityConfig(), RemovalConfig(enabled=False), 600, 40.0)
    whole = Schedule.build(model, DensityConfig(), RemovalConfig(enabled=False), 30000, 40.0)
    assert short.lr_decay_steps == whole.lr_decay_steps == 30000
    for step in (0, 250, 599):
        for group in ("means", "pose_rotation", "pose_translation"):
            assert short.learning_rate(group, short.phase(step), 1.0, 2.0) == \
                whole.learning_rate(group, whole.phase(step), 1.0, 2.0)
        assert short.phase(step) == whole.phase(step)
    assert [short.events(k).densify for k in range(600)] == [whole.events(k).densify for k in range(600)]
    rate = short.learning_rate("pose_rotation", short.phase(599), 1.0, 1.0)
    assert rate == pytest.approx(1e-3 * (1e-2) ** (599 / 30000))  # 1e-3 -> 1e-5 over 30k steps
    auto = Schedule.build(ModelConfig(), DensityConfig(), RemovalConfig(enabled=False), 600, 40.0)
    assert auto.lr_decay_steps == 600
    assert auto.learning_rate("pose_rotation", auto.phase(600), 1.0, 1.0) == pytest.approx(1e-5)


def test_the_anneal_lands_the_rates_from_where_the_schedule_has_them() -> None:
    model = ModelConfig(schedule_scale=1.0, lr_anneal_fraction=0.25)
    s = Schedule.build(model, DensityConfig(), RemovalConfig(enabled=False), 2000, 40.0)
    plain = Schedule.build(ModelConfig(schedule_scale=1.0), DensityConfig(), RemovalConfig(enabled=False), 2000, 40.0)
    assert s.lr_anneal_step == 1500 and plain.lr_anneal_step is None
    rate = lambda sch, k: sch.learning_rate("pose_rotation", sch.phase(k), 1.0, 1.0)  # noqa: E731
    for k in (0, 700, 1500):  # the same as without it up to the anneal's start, continuous there
        assert rate(s, k) == pytest.approx(rate(plain, k))
    assert rate(s, 2000) == pytest.approx(1e-5) and rate(plain, 2000) > 7e-4  # 1e-3 x 0.01^(2000/30000)
    assert all(rate(s, k + 1) < rate(s, k) for k in range(1500, 2000))


def test_gaussian_dropout_lasts_the_whole_run_unless_it_is_told_to_stop() -> None:
    paper = Schedule.build(ModelConfig(), DensityConfig(), RemovalConfig(), 1000, object_px=40.0)
    assert paper.phase(0).gaussian_dropout and paper.phase(999).gaussian_dropout
    faded = Schedule.build(ModelConfig(gaussian_dropout_until_fraction=0.7), DensityConfig(), RemovalConfig(), 1000,
                           object_px=40.0)
    assert faded.phase(699).gaussian_dropout and not faded.phase(700).gaussian_dropout
    assert Schedule.from_dict(json.loads(json.dumps(faded.to_dict()))) == faded


def test_poses_held_until_their_start_step() -> None:
    s = Schedule.build(ModelConfig(pose_start_fraction=0.25), DensityConfig(), RemovalConfig(), 400, object_px=40.0)
    assert not s.phase(99).moves("pose_rotation") and not s.phase(99).moves("pose_translation")
    assert s.phase(99).moves("means") and s.phase(100).moves("pose_rotation") and s.phase(100).moves("pose_translation")
