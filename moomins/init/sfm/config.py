"""What both SfM initialisers read before they start: their shared options and the scene.

:class:`SfmBaseOptions` holds the keys of the ``init`` group that ``init=sfm``
(:class:`~.initialiser.SfmOptions`) and ``init=sfm_plain`` (:class:`~.colmap_baseline.SfmPlainOptions`)
share: what :func:`~.finish.finish_initialisation` needs (the geometry's minimum cloud, the
metric-scale prior) and COLMAP's work folder. :func:`check_scene` says what to choose instead
when the scene cannot be reconstructed (no masks, fewer than 3 instances).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from omegaconf import MISSING

from moomins.errors import ConfigError
from moomins.init.sfm.metric_scale import MetricScaleOptions
from moomins.scene import MultiInstanceScene


@dataclass
class SfmBaseOptions:
    """The keys of ``init=sfm`` and ``init=sfm_plain`` alike."""

    name: str = MISSING  # the initialiser's name (each subclass sets its own)
    min_points: int = 50  # a cloud with fewer points: sphere geometry instead
    metric_scale: MetricScaleOptions = field(default_factory=MetricScaleOptions)
    work_dir: str | None = None  # temporary COLMAP files (None: the system's temp folder)


def check_scene(scene: MultiInstanceScene, name: str) -> None:
    """Raise a ConfigError saying what to use instead when ``init=NAME`` cannot run on ``scene``."""
    if not scene.has_masks or scene.J == 0:
        raise ConfigError(f"init={name} needs instance masks and {scene.source} has none: choose "
                          "segmenter=classical, segmenter=files or segmenter=sam3")
    if scene.J < 3:
        raise ConfigError(f"init={name} needs at least 3 instances to reconstruct the object, the "
                          f"scene has {scene.J}; use init=gt_noise")
