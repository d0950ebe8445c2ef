"""The model's configuration (Hydra group ``model``): the schema and the ONLY home of its defaults.

``conf/model/*.yaml`` start from :class:`ModelConfig` (``defaults: [base_model, _self_]``, the
schema registered by :mod:`moomins.configs.store`) and hold only what differs from it, so a wrong type
or key fails when Hydra composes. The system receives the object itself
(``OmegaConf.to_object(cfg.model)``).

Step counts below are for ``reference_steps`` training steps (2DGS's 30k) and are scaled to the
run by :mod:`moomins.schedule` (trainer.max_steps / reference_steps unless ``schedule_scale`` is
a number); fractions are of the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Union


@dataclass
class SurfelConfig:
    """``model.surfels``: the initial canonical surfels."""

    count: int = 2000  # surfels of a sphere initialisation
    albedo: float = 0.2  # Spherical Voronoi's initial raw albedo (sphere initialisation)
    # constant (the value above) | project (photo colours through the initial poses)
    albedo_init: str = "constant"
    # init (the initialiser's: sphere / points) | hull (carved from the masks when the coarse
    # phase ends; needs coarse_to_fine.translation_only)
    geometry: str = "init"
    hull_resolution: int = 64
    hull_min_fraction: float = 0.85  # a voxel stays where this fraction of the instances sees it in their mask
    hull_opacity: float = 0.5
    opacity: float = 0.1  # 2DGS's initial opacity
    roughness: float = 0.5


@dataclass
class CoarseToFineConfig:
    """``model.coarse_to_fine``: blur images and masks at first (not in the paper; sigma_rel=0 is
    the paper's schedule). See :func:`moomins.schedule.coarse_to_fine_sigma`."""

    sigma_rel: float = 0.15  # initial blur = this x the typical instance size in pixels
    until_fraction: float = 0.3  # ... gone at this fraction of the run
    # while blurred, only translations move (then the albedo is re-painted when
    # surfels.albedo_init=project)
    translation_only: bool = False


@dataclass
class LossWeights:
    """``model.loss.weights``: the weights of Eq. "Final Loss" (beta, gamma, delta)."""

    photometric: float = 1.0
    mask: float = 1.0  # beta
    normal: float = 0.05  # gamma
    distortion: float = 1000.0  # delta


@dataclass
class LossStarts:
    """``model.loss.start``: the step each term starts at (2DGS's: distortion 3000, normal 7000)."""

    photometric: int = 0
    mask: int = 0
    normal: int = 7000
    distortion: int = 3000


@dataclass
class LossConfig:
    """``model.loss``."""

    lambda_ssim: float = 0.2  # the D-SSIM weight of L_p (3DGS's)
    weights: LossWeights = field(default_factory=LossWeights)
    start: LossStarts = field(default_factory=LossStarts)


@dataclass
class LearningRates:
    """``model.lr``: initial (and final, for the exponentially decaying ones) learning rates.

    Surfel rates are 2DGS's; albedo and roughness Spherical Voronoi's; the position rate is
    multiplied by the canonical extent and the pose translation rate is in units of the pose
    module's reference length (see ``poses.py``), so both keep their meaning in any units.
    """

    means: float = 1.6e-4  # x canonical extent, decaying to means_final
    means_final: float = 1.6e-6
    quats: float = 1e-3
    log_scales: float = 5e-3
    opacity_logits: float = 0.05
    albedo: float = 2.5e-3
    roughness_logits: float = 6e-3
    pose_rotation: float = 1e-3  # decaying to pose_rotation_final over the run (Sec. 4.4)
    pose_rotation_final: float = 1e-5
    pose_translation: float = 1e-3  # in units of the median camera distance, see models/poses.py
    pose_translation_final: float = 1e-5


@dataclass
class IlluminationConfig:
    """``model.illumination``: the keyword arguments of :class:`~moomins.models.illumination.Illumination`."""

    use_far: bool = True
    use_near: bool = True
    far: dict[str, Any] = field(default_factory=dict)  # FarField keyword arguments
    near: dict[str, Any] = field(default_factory=dict)  # NearField keyword arguments
    lr: dict[str, float] = field(default_factory=dict)  # overrides of the illumination's learning rates


@dataclass
class ModelConfig:
    """The MooMIns model (Sec. 4 of the paper) and moomins' additions to it."""

    reference_steps: int = 30000
    # auto (the reference schedule's step counts and rate decay stretched to trainer.max_steps) | a
    # number: those step counts x it (1: the run is the first max_steps steps of the reference run)
    schedule_scale: Union[int, float, str] = "auto"
    surfels: SurfelConfig = field(default_factory=SurfelConfig)
    instance_dropout: float = 0.6  # r_j
    gaussian_dropout: float = 0.3  # r_i
    # r_i applies until this fraction of the run, then no Gaussian dropout (1: the paper's constant
    # rate). The fixed-point study of issue 11 found it moves the released GT poses most after L_m.
    gaussian_dropout_until_fraction: float = 1.0
    background: str = "random"  # random | black | white
    # The surfels' shape (means, rotations, scales, opacities) is held fixed for this fraction of
    # the run while poses and albedo fit (0: the paper).
    shape_start_fraction: float = 0.0
    # The instance poses are held at their initial values for this fraction of the run (0: the
    # paper). Not a training schedule: the fixed-point study (+experiment=fixed_point) fits the
    # object at GT poses first, then releases the poses to see where the loss holds them.
    pose_start_fraction: float = 0.0
    # Over this last fraction of the run the decaying rates (positions, poses) go on from where the
    # schedule has them down to their final values (0: off, the paper). For a run that is the
    # first steps of the reference schedule (schedule_scale=1), whose rates are still near their
    # starting values at its end: the poses land instead of jittering at ~1e-3.
    lr_anneal_fraction: float = 0.0
    # Before the first step, move each instance parallel to the image plane so that the object's
    # centre projects on its mask's centroid (moomins/init/priors/mask_centring.py; not in the paper).
    # The initial evaluation ("init" in metrics.json) sees the centred poses.
    centre_on_masks: bool = False
    mask_band_px: int = 1  # L_m ignores this many px on both sides of mask boundaries (0: the paper)
    coarse_to_fine: CoarseToFineConfig = field(default_factory=CoarseToFineConfig)
    diffuse_warmup_steps: int = 700  # Spherical Voronoi: diffuse only at first
    normal_depth: str = "median"  # the depth L_n differentiates (2DGS uses median for objects)
    loss: LossConfig = field(default_factory=LossConfig)
    lr: LearningRates = field(default_factory=LearningRates)
    illumination: IlluminationConfig = field(default_factory=IlluminationConfig)


__all__ = ["ModelConfig", "SurfelConfig", "CoarseToFineConfig", "LossConfig", "LossWeights", "LossStarts",
           "LearningRates", "IlluminationConfig"]
