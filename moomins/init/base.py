"""What every scene initialiser returns: starting poses and a starting geometry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np


@dataclass
class Initialisation:
    """Starting values for the optimisation of one scene.

    R (J,3,3), t (J,3): T_c_o per instance of the scene, in ``units``.
    geometry: "sphere" (``radius``, ``center`` in the object frame) or "points" (``points``
        (P,3) object frame, ``colours`` (P,C) in [0,1] or None).
    units: "mm" when the poses are metric (ground truth, or SfM with a scale prior), else "sfm".
    report: what the initialiser did, for the run log and metrics.json.
    """

    R: np.ndarray
    t: np.ndarray
    geometry: str
    units: str
    radius: Optional[float] = None
    center: Optional[np.ndarray] = None
    points: Optional[np.ndarray] = None
    colours: Optional[np.ndarray] = None
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.R.ndim != 3 or self.R.shape[1:] != (3, 3) or self.t.shape != (self.R.shape[0], 3):
            raise ValueError(f"Initialisation needs R (J,3,3), t (J,3); got {self.R.shape}, {self.t.shape}")
        if self.geometry == "sphere" and not (self.radius and self.radius > 0):
            raise ValueError("a sphere initialisation needs a positive radius")
        if self.geometry == "points" and (self.points is None or len(self.points) == 0):
            raise ValueError("a point initialisation needs points")
