"""The run's schedule: the ONLY place that knows the run's length and what each step does.

One :class:`Schedule` is built at the start of a run (:meth:`Schedule.build`) from the model
config, the ADC and instance-removal configs, ``trainer.max_steps`` and the typical instance size
in pixels. After that everything that changes with the step is a function of the step
(threestudio's ``Updateable.update_step`` / ``C()`` idea):

* :meth:`Schedule.phase` — what training step ``step`` uses (``step`` = the steps done before
  it): the coarse-to-fine blur in pixels, which parameter groups are frozen (translations alone
  while blurred, the surfels' shape until it is released), the diffuse-only warm-up, which loss
  terms are on, and (:meth:`Schedule.learning_rate`) each group's learning rate, with the
  exponential decays over the run.
* :meth:`Schedule.events` — what happens once ``step`` steps are done: density control gathers
  statistics, densifies, resets opacities; robust instance removal checks; the instances' depths
  are searched (:mod:`moomins.strategy.depth_search`); the coarse phase ends
  and the re-initialisers run (re-carve the geometry, re-paint the albedo). The strategies run
  right after the optimizer update that completes ``step``; the re-initialisers right before the
  next step renders.

The schedule is plain data (:meth:`to_dict`, :meth:`from_dict`): everything is fixed when it is
built, so it can be stored with a run and rebuilt exactly.

Step counts of the configs are for ``reference_steps`` steps (2DGS's 30k) and are scaled by
``max_steps / reference_steps`` (or an explicit ``schedule_scale``); fractions are of the run.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Optional, Union

from moomins.configs.callbacks import DensityConfig, DepthSearchConfig, RemovalConfig
from moomins.configs.model import ModelConfig
from moomins.errors import ConfigError

# The surfels' shape (held fixed before the shape start); albedo and roughness are not in it:
# painting the object while its shape waits is the point of the delay.
SHAPE_GROUPS = ("means", "quats", "log_scales", "opacity_logits")
POSE_GROUPS = ("pose_rotation", "pose_translation")
LOSS_TERMS = ("photometric", "mask", "normal", "distortion")


def schedule_scale(scale: Union[int, float, str, None], reference_steps: int, steps: int, where: str) -> float:
    """The factor applied to a config's step counts: ``steps / reference_steps`` for "auto"."""
    if scale in (None, "auto"):
        return steps / float(reference_steps)
    if isinstance(scale, str):
        raise ConfigError(f"{where}.schedule_scale must be 'auto' or a number, got {scale!r}")
    return float(scale)


def coarse_to_fine_sigma(step: int, sigma_start_px: float, until_step: int) -> float:
    """Blur of the coarse-to-fine schedule at ``step``: linear from sigma_start_px to 0 at until_step.

    Not in the paper. Initial translations off by a good fraction of an object (the XYZ protocol's
    30 mm, the demo's 5 % of the camera distance) leave rendered and photographed instances
    barely overlapping, and sharp textures then give pose gradients that point anywhere.
    Comparing blurred images and masks first widens the basin (the classical coarse-to-fine of
    image registration); the blur is gone long before the end, so the optimum is unchanged.
    """
    if until_step <= 0 or step >= until_step:
        return 0.0
    return float(sigma_start_px) * (1.0 - step / until_step)


def exponential_lr(start: float, end: float, step: int, total: int) -> float:
    """log-linear interpolation start → end over ``total`` steps (3DGS's position schedule)."""
    if total <= 0 or start <= 0 or end <= 0:
        return start
    s = min(max(step / total, 0.0), 1.0)
    return math.exp((1 - s) * math.log(start) + s * math.log(end))


@dataclass(frozen=True)
class LossTerms:
    """Which terms of Eq. "Final Loss" a step computes (a term is off before its start step)."""

    photometric: bool
    mask: bool
    normal: bool
    distortion: bool


@dataclass(frozen=True)
class Phase:
    """What training step ``step`` uses (``step`` = the steps done before it)."""

    step: int
    blur_px: float  # coarse-to-fine blur of images and masks (0: none)
    translation_only: bool  # the coarse phase: only the translations move
    shape_frozen: bool  # the surfels' shape (SHAPE_GROUPS) does not move yet
    poses_frozen: bool  # the instance poses (POSE_GROUPS) do not move yet
    gaussian_dropout: bool  # DropGaussian's r_i applies to this step's canonical surfels
    diffuse_only: bool  # Spherical Voronoi's warm-up: no specular light
    losses: LossTerms

    def moves(self, group: str) -> bool:
        """Whether the parameter group named ``group`` is optimised in this step."""
        if self.poses_frozen and group in POSE_GROUPS:
            return False
        if self.translation_only:
            return group == "pose_translation"
        return not (self.shape_frozen and group in SHAPE_GROUPS)


@dataclass(frozen=True)
class DensitySteps:
    """ADC's 2DGS schedule scaled to the run; its clock starts at ``offset`` (the shape release)."""

    offset: int
    densify_from: int
    densify_until: int
    densify_every: int
    reset_every: int
    reset_pause: int = 0

    def paused(self, step: int) -> bool:
        """True in the ``reset_pause`` steps strictly after an opacity reset (the reset step itself
        densifies first, as 3DGS does at 3000). ``step`` on ADC's clock."""
        last = (step // self.reset_every) * self.reset_every
        return 0 < last < self.densify_until and 0 < step - last < self.reset_pause


@dataclass(frozen=True)
class Events:
    """What happens once ``step`` steps are done."""

    step: int
    gather: bool  # density control adds the step's positional gradients to its statistics
    densify: bool  # ... then clones, splits and prunes
    prune_big: bool  # ... pruning world- and screen-size giants too (after the first opacity reset)
    opacity_reset: bool
    removal_check: bool  # robust instance removal evaluates every active instance
    depth_search: bool  # every active instance's depth is searched by render and compare
    reinitialise: bool  # the coarse phase has ended: re-carve / re-paint before the next step


def scaled_density_steps(adc: DensityConfig, steps: int, model: ModelConfig, offset: int = 0) -> DensitySteps:
    """The 2DGS schedule (500, 15000, 100, 3000 of 30k steps) scaled to ``steps`` ADC steps.

    Start, stop and reset interval scale with the run; the densification interval too but never
    below ``min_interval``; the reset interval never below ``min_reset_every``; the pause after a
    reset does not scale (see :mod:`moomins.strategy.density`). ``reference_steps`` and
    ``schedule_scale`` left at None are the model's.
    """
    reference = adc.reference_steps if adc.reference_steps is not None else model.reference_steps
    scale = schedule_scale(adc.schedule_scale if adc.schedule_scale is not None else model.schedule_scale,
                           reference, steps, "callbacks.adc")
    every = max(int(adc.min_interval), int(round(adc.densify_every * scale)), 1)
    return DensitySteps(
        offset=int(offset),
        densify_from=int(round(adc.densify_from * scale)),
        densify_until=int(round(adc.densify_until * scale)),
        densify_every=every,
        reset_every=max(every, int(adc.min_reset_every), int(round(adc.reset_every * scale))),
        reset_pause=int(adc.reset_pause),
    )


def fraction_steps(config: Union[RemovalConfig, DepthSearchConfig], max_steps: int) -> tuple[int, ...]:
    """The steps (1..max_steps) of a strategy that runs at fractions of the run (``at_fractions``)
    and at explicit steps (``steps``): instance removal's checks, the depth searches."""
    steps = {int(round(float(f) * max_steps)) for f in config.at_fractions}
    steps |= {int(s) for s in config.steps}
    return tuple(sorted(s for s in steps if 0 < s <= max_steps))



@dataclass(frozen=True)
class Schedule:
    """Every step position of one run (see the module docstring); build it with :meth:`build`."""

    max_steps: int
    blur_start_px: float
    blur_until_step: int
    translation_only: bool
    shape_start_step: int
    pose_start_step: int
    gaussian_dropout_until_step: int
    diffuse_until_step: int
    loss_starts: dict[str, int]
    reinitialise_step: int
    lr_decay: dict[str, tuple[float, float]]  # group -> (initial, final) rate ("means": x extent)
    density: Optional[DensitySteps]  # None: density control is off
    removal_steps: tuple[int, ...]
    removal_every: int  # 0: only at removal_steps
    depth_search_steps: tuple[int, ...] = ()
    # the steps over which the decaying rates go from initial to final: the run's own length with
    # schedule_scale "auto"; reference_steps x scale with an explicit scale (None: max_steps)
    lr_decay_steps: Optional[int] = None
    # from this step on the decaying rates anneal to their final values by the run's end (None: never)
    lr_anneal_step: Optional[int] = None

    @classmethod
    def build(cls, model: ModelConfig, adc: DensityConfig, removal: RemovalConfig, max_steps: int,
              object_px: float, depth_search: Optional[DepthSearchConfig] = None) -> "Schedule":
        """The schedule of a run of ``max_steps`` steps on instances ``object_px`` pixels across
        (``depth_search`` None or disabled: no depth searches)."""
        scale = schedule_scale(model.schedule_scale, model.reference_steps, max_steps, "model")
        c2f = model.coarse_to_fine
        blur_until = int(round(float(c2f.until_fraction) * max_steps))
        shape_start = int(round(float(model.shape_start_fraction) * max_steps))
        lr = model.lr
        density = None
        if adc.mode != "off":
            # ADC's clock starts when the model releases the surfels' shape: its 2DGS schedule is
            # scaled to the steps that remain.
            density = scaled_density_steps(adc, max(max_steps - shape_start, 1), model, offset=shape_start)
        return cls(
            max_steps=int(max_steps),
            blur_start_px=float(float(c2f.sigma_rel) * object_px),
            blur_until_step=blur_until,
            translation_only=bool(c2f.translation_only),
            shape_start_step=shape_start,
            pose_start_step=int(round(float(model.pose_start_fraction) * max_steps)),
            gaussian_dropout_until_step=int(round(float(model.gaussian_dropout_until_fraction) * max_steps)),
            diffuse_until_step=int(round(model.diffuse_warmup_steps * scale)),
            loss_starts={name: int(round(getattr(model.loss.start, name) * scale)) for name in LOSS_TERMS},
            # The coarse phase moved the instances: whatever was derived from the initial poses is
            # derived again from the new ones. Without a translation-only phase that happens once,
            # before the first step.
            reinitialise_step=blur_until if c2f.translation_only else 0,
            lr_decay={"means": (lr.means, lr.means_final),
                      "pose_rotation": (lr.pose_rotation, lr.pose_rotation_final),
                      "pose_translation": (lr.pose_translation, lr.pose_translation_final)},
            density=density,
            removal_steps=fraction_steps(removal, max_steps) if removal.enabled else (),
            removal_every=int(removal.every_n_steps) if removal.enabled else 0,
            depth_search_steps=fraction_steps(depth_search, max_steps)
            if depth_search is not None and depth_search.enabled else (),
            lr_decay_steps=max(int(round(model.reference_steps * scale)), 1),
            lr_anneal_step=None if float(model.lr_anneal_fraction) <= 0.0
            else int(round((1.0 - float(model.lr_anneal_fraction)) * max_steps)),
        )

    def phase(self, step: int) -> Phase:
        """What training step ``step`` (the steps done before it) uses."""
        return Phase(
            step=int(step),
            blur_px=coarse_to_fine_sigma(step, self.blur_start_px, self.blur_until_step),
            translation_only=self.translation_only and step < self.blur_until_step,
            shape_frozen=step < self.shape_start_step,
            poses_frozen=step < self.pose_start_step,
            gaussian_dropout=step < self.gaussian_dropout_until_step,
            diffuse_only=step < self.diffuse_until_step,
            losses=LossTerms(**{name: step >= self.loss_starts[name] for name in LOSS_TERMS}),
        )

    def learning_rate(self, group: str, phase: Phase, initial: float, extent: float) -> float:
        """The learning rate of the parameter group ``group`` in the training step of ``phase``.

        0 while the phase freezes the group; for the decaying groups the exponential decay over
        ``lr_decay_steps`` (the position rates in units of the canonical ``extent``); else
        ``initial``. Like every step count of the reference schedule, the decay's length is
        ``reference_steps`` x the schedule's scale: the run's length with "auto", and with an
        explicit scale the reference's own per-step decay, so that ``model.schedule_scale=1
        trainer.max_steps=N`` runs exactly the first N steps of the 30k schedule. With
        ``lr_anneal_step`` the rates then go on from where they are to their final values at the
        run's last step (``model.lr_anneal_fraction``).
        """
        if not phase.moves(group):
            return 0.0
        if group not in self.lr_decay:
            return initial
        start, end = self.lr_decay[group]
        if group == "means":
            start, end = start * extent, end * extent
        horizon = self.lr_decay_steps or self.max_steps
        anneal = self.lr_anneal_step
        if anneal is None or phase.step < anneal:
            return exponential_lr(start, end, phase.step, horizon)
        # the landing: from the rate the schedule has at the anneal's start to the final rate
        reached = exponential_lr(start, end, anneal, horizon)
        return exponential_lr(reached, end, phase.step - anneal, max(self.max_steps - anneal, 1))

    def events(self, step: int) -> Events:
        """What happens once ``step`` steps are done."""
        gather = densify = prune_big = reset = False
        d = self.density
        if d is not None:
            clock = step - d.offset
            gather = 0 <= clock < d.densify_until
            densify = gather and clock > d.densify_from and clock % d.densify_every == 0 and not d.paused(clock)
            prune_big = clock > d.reset_every  # 3DGS: size pruning starts after the first opacity reset
            reset = gather and clock > 0 and clock % d.reset_every == 0
        every = self.removal_every
        return Events(
            step=int(step), gather=gather, densify=densify, prune_big=prune_big, opacity_reset=reset,
            removal_check=step in self.removal_steps or (every > 0 and step > 0 and step % every == 0),
            depth_search=step in self.depth_search_steps,
            reinitialise=step == self.reinitialise_step,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain values (JSON-serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "Schedule":
        """The schedule :meth:`to_dict` wrote."""
        values = dict(values)
        values["density"] = None if values["density"] is None else DensitySteps(**values["density"])
        values["removal_steps"] = tuple(values["removal_steps"])
        values["depth_search_steps"] = tuple(values.get("depth_search_steps", ()))  # runs before it existed
        values["lr_decay"] = {k: (float(v[0]), float(v[1])) for k, v in values["lr_decay"].items()}
        return cls(**values)


__all__ = ["Schedule", "Phase", "Events", "LossTerms", "DensitySteps", "scaled_density_steps", "fraction_steps",
           "coarse_to_fine_sigma", "exponential_lr", "schedule_scale", "SHAPE_GROUPS", "POSE_GROUPS", "LOSS_TERMS"]
