"""The ``callbacks`` group: the training loop's strategies and the run's callbacks, with their defaults.

``adc``, ``instance_removal`` and ``depth_search`` configure the strategies the training step calls after every
optimizer update (:mod:`moomins.strategy`); the rest configure Lightning callbacks
(:mod:`moomins.callbacks`). ``conf/callbacks/default.yaml`` starts from :class:`CallbacksConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Union

from moomins.eval.mesh import MeshOptions


@dataclass
class DensityConfig:
    """``callbacks.adc``: adaptive density control (:mod:`moomins.strategy.density`).

    Step counts are 2DGS's for ``reference_steps`` (30k) and scale with the run like the model's
    schedule (:func:`moomins.schedule.scaled_density_steps`).
    """

    mode: str = "multi_instance"  # multi_instance (Eq. tau_new) | standard (Eq. tresh on the composed image) | off
    grad_threshold: float = 0.0002  # tau on the mean NDC positional gradient
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    reset_every: int = 3000  # opacity reset interval
    reference_steps: Optional[int] = None  # None: the model's (model.reference_steps)
    schedule_scale: Optional[Union[int, float, str]] = None  # "auto" or a number; None: the model's
    min_interval: int = 10  # the scaled densify interval never drops below this many steps
    # steps without densification after an opacity reset (not scaled: the opacity lr is per step)
    reset_pause: int = 100
    min_reset_every: int = 200  # the scaled reset interval never drops below this
    clone_scale: float = 0.01  # x extent: clone at or below, split above
    prune_opacity: float = 0.05
    reset_opacity: float = 0.01
    prune_world_scale: float = 0.1  # x extent, after the first reset
    prune_screen_px: float = 20.0  # screen radius, after the first reset
    max_surfels: int = 20000  # growth cap (CPU runs stay bounded)


@dataclass
class RemovalConfig:
    """``callbacks.instance_removal``: robust instance removal (:mod:`moomins.strategy.removal`)."""

    enabled: bool = True
    at_fractions: list[float] = field(default_factory=lambda: [0.5, 0.7, 0.9])  # of trainer.max_steps
    steps: list[int] = field(default_factory=list)  # and at these absolute steps
    every_n_steps: int = 0  # and every this many steps (0: off)
    threshold_sigma: float = 2.0
    max_fraction: float = 0.2  # of ALL instances, over the whole run


@dataclass
class DepthSearchConfig:
    """``callbacks.depth_search``: each instance's depth by render and compare (:mod:`moomins.strategy.depth_search`)."""

    enabled: bool = True
    # of trainer.max_steps; 1.0 is after the last update, before the final evaluation. Measured on
    # finished 1200-step runs (issue 11): one search at the end takes die40 MTE 19.6 -> 14.7 mm
    # (demo 9.9 -> 9.4); a second round right after moves nothing more.
    at_fractions: list[float] = field(default_factory=lambda: [0.8, 1.0])
    steps: list[int] = field(default_factory=list)  # and at these absolute steps
    # candidate depths t_z x (1 + s), s on an even grid over [-span, span]: the staged schedule's
    # instances end with depth ratios scattered by 2.5-3 % (std), so +-4 % holds all but outliers
    span: float = 0.04
    candidates: int = 9  # odd, so that the current depth (s = 0) is one of them
    margin_rel: float = 0.15  # a cell reaches this x the typical instance size (px) past its mask
    mask_weight: float = 1.0  # weight of |alpha - M_v| beside the colour L1 in a cell's error


@dataclass
class RecoveryConfig:
    """``callbacks.pose_recovery``: a second chance for the instances robust removal flags, by a
    search of their rotation over SO(3) (:mod:`moomins.strategy.recovery`); needs instance removal."""

    # Off by default: on the demo's fitted dice (~25 px) it brought back none of 6 instances turned by
    # 120 degrees (benchmarks/recovery.py), and on the demo with 3 such instances (init.outliers=3)
    # robust removal flagged none of them, so it never ran (issue 12's note)
    enabled: bool = False
    views: int = 48  # object directions turned to the camera (a Fibonacci sphere) ...
    inplane: int = 12  # ... x in-plane angles: 576 coarse candidates, about 30 degrees apart
    coarse_surfels: int = 3000  # the most opaque surfels render the coarse grid (scales grown to match)
    crop_px: int = 40  # the crop's longer side after resampling
    margin_rel: float = 0.25  # the crop extends this x the instance size past its mask
    # coarse candidates refined: the coarse grid's ranking (few surfels) is noisy; with 3, a 24 x 8 grid
    # missed a 120-degree turn of a test object that 12 x 6 and 48 x 12 found (tests/strategy/test_recovery.py)
    top_k: int = 4
    refine_deg: float = 8.0  # the pattern search's first step; halved down to ...
    refine_min_deg: float = 0.5
    mask_weight: float = 1.0  # weight of |alpha - M_v| beside the colour L1
    # the best rotation replaces the current one only if its error is below this x the current's
    accept: float = 0.8


@dataclass
class EvaluationConfig:
    """``callbacks.evaluation``."""

    every_n_steps: int = 100  # MRE/MTE logged every this many steps (0: only at the start and end)


@dataclass
class MeshEvalConfig:
    """``callbacks.mesh_eval``: the mesh of the canonical object and its Chamfer distance."""

    enabled: bool = True
    stages: list[str] = field(default_factory=lambda: ["init", "final"])  # mesh_init.ply, mesh.ply
    icp: bool = True  # refine the pose alignment by similarity ICP before d_c
    # reject an ICP whose scale leaves this range (x the start's)
    icp_scale_range: list[float] = field(default_factory=lambda: [0.5, 2.0])
    opaque_init: bool = True  # "init" mesh of the surfels made opaque (they start at opacity 0.1)
    mesh: MeshOptions = field(default_factory=MeshOptions)  # lengths relative to the object radius


@dataclass
class ImageLoggingConfig:
    """``callbacks.image_logging``: TensorBoard images."""

    enabled: bool = True
    every_n_steps: int = 500  # 0: only at the end
    log_mesh: bool = True


@dataclass
class CallbacksConfig:
    """The ``callbacks`` group."""

    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    adc: DensityConfig = field(default_factory=DensityConfig)
    instance_removal: RemovalConfig = field(default_factory=RemovalConfig)
    depth_search: DepthSearchConfig = field(default_factory=DepthSearchConfig)
    pose_recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    mesh_eval: MeshEvalConfig = field(default_factory=MeshEvalConfig)
    image_logging: ImageLoggingConfig = field(default_factory=ImageLoggingConfig)
    progress_bar: bool = True  # step, loss, surfels, MRE (needs trainer.enable_progress_bar)


__all__ = ["CallbacksConfig", "DensityConfig", "RemovalConfig", "DepthSearchConfig", "RecoveryConfig", "EvaluationConfig", "MeshEvalConfig",
           "ImageLoggingConfig"]
