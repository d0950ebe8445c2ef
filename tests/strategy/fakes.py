"""A stand-in for MooMInsSystem with exactly what the strategies are given (no shading, no losses)."""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from moomins.models.compose import ComposedScene, compose_instances
from moomins.models.poses import InstancePoses
from moomins.models.surfels import PARAMETER_NAMES, CanonicalSurfels


def make_surfels(means: Tensor, scales: Tensor, opacities: Tensor, quats: Optional[Tensor] = None,
                 ids: Optional[Tensor] = None) -> CanonicalSurfels:
    """Surfels whose albedo channel 0 carries an id (to follow rows through surgery)."""
    n = means.shape[0]
    quats = quats if quats is not None else torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1)
    ids = ids if ids is not None else torch.arange(n, dtype=torch.float32)
    return CanonicalSurfels(
        means=means.float(), quats=quats.float(), log_scales=torch.log(scales.float()),
        opacity_logits=torch.logit(opacities.float()), albedo=ids[:, None].float(),
        roughness_logits=torch.zeros(n, 1),
    )


class FakeSystem:
    """Surfels + poses + one Adam with MooMInsSystem's named surfel groups."""

    def __init__(self, surfels: CanonicalSurfels, R: Tensor, t: Tensor, K: Tensor, width: int = 64,
                 height: int = 64, extent: Optional[float] = None) -> None:
        self.surfels = surfels
        self.poses = InstancePoses(R, t, trans_scale=1.0)
        self.K = K.float()
        self.width, self.height = width, height
        self.extent = float(extent if extent is not None else surfels.radius())
        self.near, self.far = 0.01, 100.0
        groups = [{"name": name, "params": [surfels.params[name]], "lr": 1e-3} for name in PARAMETER_NAMES]
        groups.append({"name": "pose_rotation", "params": [self.poses.rot6d], "lr": 1e-3})
        groups.append({"name": "pose_translation", "params": [self.poses.trans], "lr": 1e-3})
        self.optimizer = torch.optim.Adam(groups, eps=1e-15)

    def compose(self, kept_index: Tensor, dropout: bool = False) -> ComposedScene:
        R, t = self.poses.matrices()
        return compose_instances(self.surfels.activated(), R, t, kept_index)


def camera(f: float = 100.0, size: int = 64) -> Tensor:
    c = (size - 1) / 2.0
    return torch.tensor([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
