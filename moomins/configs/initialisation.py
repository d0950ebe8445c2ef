"""The ``init`` and ``segmenter`` groups: schemas that give the keys and their types.

Their VALUES live in ``conf/init/*.yaml`` and ``conf/segmenter/*.yaml`` (each file starts from
its ``base_NAME`` schema here): the initialisers and segmenters (:mod:`moomins.init`) keep
receiving the composed mapping as before, with their own option classes, and the init tests
read ``conf/init/*.yaml`` directly. So these schemas hold no defaults (``MISSING``): a key the
YAML does not give stays missing, a key it gives must exist here with its type, and a
command-line value of the wrong type or an unknown key fails when the config is composed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional, Union

from omegaconf import MISSING


@dataclass
class GtNoiseInitConfig:
    """``init=gt_noise``: GT poses perturbed by exactly rot_deg / trans; sphere geometry."""

    name: str = "gt_noise"
    rot_deg: float = MISSING
    trans: float = MISSING
    trans_rel: Optional[float] = MISSING
    radius: Union[int, float, str] = MISSING  # a number | diameter | silhouette
    radius_scale: float = MISSING


@dataclass
class MetricScaleConfig:
    """``init.metric_scale``: one optional prior (mm)."""

    object_diameter: Optional[float] = MISSING
    plane_distance: Optional[float] = MISSING


@dataclass
class SfmFeaturesConfig:
    """``init.features`` (moomins/init/sfm/features.py)."""

    target_size: float = MISSING
    max_upsample: float = MISSING
    contrast: float = MISSING
    edge: float = MISSING
    layers: int = MISSING
    erode_px: float = MISSING
    colour_radius: float = MISSING
    max_keypoints: int = MISSING
    context_object: float = MISSING
    context_radius: float = MISSING
    context_grid: int = MISSING
    tilt: float = MISSING
    tilt_angles: int = MISSING
    tilt_max_keypoints: int = MISSING
    duplicate_px: float = MISSING


@dataclass
class SfmMatchingConfig:
    """``init.matching`` (moomins/init/sfm/matching.py)."""

    ratio: float = MISSING
    mutual: bool = MISSING
    context_max: Optional[float] = MISSING
    colour_max: Optional[float] = MISSING
    min_matches: int = MISSING
    duplicate_px: float = MISSING


@dataclass
class SfmMapperConfig:
    """``init.mapper`` (moomins/init/sfm/colmap.py)."""

    min_model_size: int = MISSING
    init_min_num_inliers: int = MISSING
    abs_pose_min_num_inliers: int = MISSING
    min_num_matches: int = MISSING
    init_min_tri_angle: float = MISSING
    ignore_two_view_tracks: bool = MISSING


@dataclass
class SfmFlipConfig:
    """``init.flip``."""

    margin: float = MISSING


@dataclass
class SfmPnPConfig:
    """``init.pnp`` (moomins/init/sfm/pnp.py)."""

    ratio: float = MISSING
    context_max: Optional[float] = MISSING
    max_error: float = MISSING
    min_inliers: int = MISSING
    min_inlier_ratio: float = MISSING
    max_rounds: int = MISSING
    filter_error: float = MISSING


@dataclass
class SfmInitConfig:
    """``init=sfm``: zero-shot initialisation from the masked instances (moomins/init/sfm/initialiser.py)."""

    name: str = "sfm"
    features: SfmFeaturesConfig = field(default_factory=SfmFeaturesConfig)
    matching: SfmMatchingConfig = field(default_factory=SfmMatchingConfig)
    mapper: SfmMapperConfig = field(default_factory=SfmMapperConfig)
    mapper_runs: int = MISSING
    stop_quality: float = MISSING
    flip: SfmFlipConfig = field(default_factory=SfmFlipConfig)
    pnp: SfmPnPConfig = field(default_factory=SfmPnPConfig)
    merge: bool = MISSING
    min_points: int = MISSING
    metric_scale: MetricScaleConfig = field(default_factory=MetricScaleConfig)
    work_dir: Optional[str] = MISSING


@dataclass
class SfmPlainInitConfig:
    """``init=sfm_plain``: the paper's SfM step as COLMAP runs it (moomins/init/sfm/colmap_baseline.py)."""

    name: str = "sfm_plain"
    sift: dict[str, Any] = MISSING  # COLMAP SiftExtractionOptions overrides
    mapper: dict[str, Any] = MISSING  # IncrementalMapper/Triangulator/Pipeline overrides
    min_model_size: int = MISSING
    min_points: int = MISSING
    metric_scale: MetricScaleConfig = field(default_factory=MetricScaleConfig)
    work_dir: Optional[str] = MISSING


@dataclass
class GtSegmenterConfig:
    """``segmenter=gt``: the masks the scene reader loaded."""

    name: str = "gt"


@dataclass
class FilesSegmenterConfig:
    """``segmenter=files``: masks from a folder of PNGs, a label PNG or a COCO JSON."""

    name: str = "files"
    path: str = MISSING
    amodal: Optional[str] = MISSING
    image_id: Optional[int] = MISSING


@dataclass
class ClassicalSegmenterConfig:
    """``segmenter=classical``: offline segmentation of objects on a plain support (moomins/init/segmentation/classical.py)."""

    name: str = "classical"
    threshold: float = MISSING
    shadow_angle: float = MISSING
    shadow_darkest: float = MISSING
    border: float = MISSING
    poly_degree: int = MISSING
    open_px: float = MISSING
    close_px: float = MISSING
    refine_boundary: bool = MISSING
    split: bool = MISSING
    split_area: float = MISSING
    split_solidity: float = MISSING
    min_area: float = MISSING
    max_area: float = MISSING
    min_pixels: int = MISSING


@dataclass
class Sam3SegmenterConfig:
    """``segmenter=sam3``: SAM 3 prompted with a text description, from a local checkpoint."""

    name: str = "sam3"
    prompt: str = MISSING
    checkpoint: str = MISSING
    device: str = MISSING  # auto | cpu | cuda
    confidence: float = MISSING
    min_pixels: int = MISSING


INIT_SCHEMAS: dict[str, type] = {"gt_noise": GtNoiseInitConfig, "sfm": SfmInitConfig, "sfm_plain": SfmPlainInitConfig}
SEGMENTER_SCHEMAS: dict[str, type] = {"gt": GtSegmenterConfig, "files": FilesSegmenterConfig,
                                      "classical": ClassicalSegmenterConfig, "sam3": Sam3SegmenterConfig}

__all__ = ["GtNoiseInitConfig", "SfmInitConfig", "SfmPlainInitConfig", "MetricScaleConfig", "GtSegmenterConfig",
           "FilesSegmenterConfig", "ClassicalSegmenterConfig", "Sam3SegmenterConfig", "INIT_SCHEMAS",
           "SEGMENTER_SCHEMAS"]
