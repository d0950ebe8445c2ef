"""The scene illumination U = {U_far, U_near} of reflection-based Spherical Voronoi shading.

Everything is in the camera frame: the light is fixed to the scene and the camera never moves, so
the camera frame is the scene frame (MooMIns Sec. 4.4; ``REFERENCES.md``). U is a single intensity
channel (MooMIns: "we restrict U to only model the single-channel intensity of illumination").

    c_spec = ā c_far + (1 - ā) c_near        (SV's far/near blend)

with c_far from the cubemap :class:`FarField`, c_near and ā from the probes :class:`NearField`.
The ablations "w/o U_far" / "w/o U_near" switch one part off (c_spec is then the other alone);
with both off there is no specular term.
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from torch import Tensor, nn

from moomins.models.illumination.cubemap import FarField
from moomins.models.illumination.probes import NearField

__all__ = ["FarField", "NearField", "Illumination", "DEFAULT_LEARNING_RATES"]

# SV's learning rates (REFERENCES.md).
DEFAULT_LEARNING_RATES: dict[str, float] = {
    "cubemap": 2e-3,
    "probe_sites": 2e-3,
    "probe_colours": 1.5e-4,
    "probe_blend": 1e-3,
}


class Illumination(nn.Module):
    """U = {U_far, U_near}: the single-channel specular light along reflected directions.

    Args:
        use_far: keep U_far (False: the ablation "w/o U_far").
        use_near: keep U_near (False: the ablation "w/o U_near").
        far: keyword arguments of :class:`FarField` (face_size=256, init_value=0.25).
        near: keyword arguments of :class:`NearField` (num_probes=128, num_sites=2048,
            sites_per_cell=8, lookup_resolution=32, num_blend=8, init_colour=0.25,
            init_blend_logit=0, refresh_every=500, refresh_angle=0.005).
        lr: learning rates overriding :data:`DEFAULT_LEARNING_RATES` by group name.
    """

    def __init__(
        self,
        use_far: bool = True,
        use_near: bool = True,
        far: Optional[dict[str, Any]] = None,
        near: Optional[dict[str, Any]] = None,
        lr: Optional[dict[str, float]] = None,
    ) -> None:
        super().__init__()
        self.use_far = bool(use_far)
        self.use_near = bool(use_near)
        self.far = FarField(**dict(far or {})) if self.use_far else None
        self.near = NearField(**dict(near or {})) if self.use_near else None
        self.lr = {**DEFAULT_LEARNING_RATES, **dict(lr or {})}

    def reset_probe_positions(
        self, box_min: Tensor, box_max: Tensor, generator: Optional[torch.Generator] = None
    ) -> None:
        """Place the near-field probes uniformly in the box (the bounding box of G_multi); no-op without U_near."""
        if self.near is not None:
            self.near.reset_positions(box_min, box_max, generator)

    def specular(self, points: Tensor, directions: Tensor, roughness: Tensor) -> Tensor:
        """c_spec at camera-frame points P (n, 3) along unit reflected directions w_o (n, 3).

        Args:
            points: (n, 3) shaded positions in the camera frame.
            directions: (n, 3) unit reflected directions w_o.
            roughness: (n, 1) in [0, 1].

        Returns:
            (n, 1) single-channel specular intensity: ā c_far + (1 - ā) c_near, or the enabled part
            alone, or zeros when both are off.
        """
        if self.far is not None and self.near is not None:
            c_far = self.far(directions, roughness)
            c_near, a_bar = self.near(points, directions, roughness)
            return a_bar * c_far + (1.0 - a_bar) * c_near
        if self.far is not None:
            return self.far(directions, roughness)
        if self.near is not None:
            return self.near(points, directions, roughness)[0]
        return points.new_zeros(points.shape[0], 1)

    def param_groups(self) -> list[dict[str, Any]]:
        """Optimizer groups ``{"name", "params", "lr"}`` of the enabled parts (the blend only when both are on)."""
        groups: list[dict[str, Any]] = []
        if self.far is not None:
            groups.append({"name": "cubemap", "params": [self.far.cubemap], "lr": self.lr["cubemap"]})
        if self.near is not None:
            groups.append({"name": "probe_sites", "params": [self.near.sites], "lr": self.lr["probe_sites"]})
            groups.append({"name": "probe_colours", "params": [self.near.colours], "lr": self.lr["probe_colours"]})
            if self.far is not None:
                groups.append(
                    {"name": "probe_blend", "params": [self.near.blend_logits], "lr": self.lr["probe_blend"]}
                )
        return groups
