"""Instance poses P = {R_j, t_j}: J × (6D rotation + translation), T_c_o per instance.

Rotations use the continuous 6D representation (Zhou et al. 2019; the paper cites Hempel et
al. 2022): the first two columns of R_j, Gram–Schmidt-orthonormalised.

Translation units. The paper's pose learning rate 1e-3 (decaying to 1e-5) fits scenes in
metres: Adam moves a parameter by about its learning rate per step, so 1e-3 ≈ 1 mm per step
for a camera about a metre away. moomins keeps that meaning in any unit (mm for BOP, arbitrary
for SfM) by optimising t_j / L with the reference length L = the median initial instance
depth (the camera distance): a step moves an instance by ≈ lr · L, i.e. 1e-3 of the camera
distance, whatever the units. ``trans_scale`` stores L.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from moomins.geometry import matrix_to_rotation_6d, rotation_6d_to_matrix


class InstancePoses(nn.Module):
    """J learnable T_c_o poses and the mask of instances still in play.

    Args:
        R: (J,3,3) initial rotations (object → camera).
        t: (J,3) initial translations, scene units.
        trans_scale: reference length L (scene units); None → median of t_z.
    """

    def __init__(self, R: Tensor, t: Tensor, trans_scale: float | None = None) -> None:
        super().__init__()
        if R.dim() != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
            raise ValueError(f"InstancePoses needs R (J,3,3) and t (J,3), got {tuple(R.shape)}, {tuple(t.shape)}")
        if trans_scale is None:
            trans_scale = float(t[:, 2].abs().median().clamp_min(1e-12))
        self.register_buffer("trans_scale", torch.tensor(float(trans_scale)))
        self.rot6d = nn.Parameter(matrix_to_rotation_6d(R.float()).detach().clone())
        self.trans = nn.Parameter((t.float() / trans_scale).detach().clone())
        # Instances removed by robust instance removal stay in the tensors (their ids are
        # stable) but are never kept, rendered or evaluated again.
        self.register_buffer("active", torch.ones(R.shape[0], dtype=torch.bool))

    @property
    def J(self) -> int:
        return int(self.rot6d.shape[0])

    def matrices(self) -> tuple[Tensor, Tensor]:
        """(R (J,3,3), t (J,3)) in scene units, differentiable."""
        return rotation_6d_to_matrix(self.rot6d), self.trans * self.trans_scale

    def remove(self, indices: Tensor | list[int]) -> None:
        """Permanently take instances out of play."""
        self.active[torch.as_tensor(indices, dtype=torch.long, device=self.active.device)] = False
