"""Scene composition G_multi and Gaussian dropout (MooMIns Sec. 4.4).

The canonical surfels are never rendered directly: each kept instance j places a copy of them
at its pose, and the union of the copies is rasterised from the single fixed camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from moomins.geometry import matrix_to_quaternion, quaternion_multiply
from moomins.models.surfels import ActivatedSurfels


@dataclass
class ComposedScene:
    """G_multi in the camera frame. M = (number of kept instances) × (surfels kept by dropout).

    ``canonical_index`` (M,) and ``instance_index`` (M,) say which canonical surfel i and which
    instance j each composed surfel is, so that per-surfel signals (the densification gradient,
    visibility) can be summed back onto the canonical set.
    """

    means: Tensor  # (M,3)
    quats: Tensor  # (M,4) wxyz
    scales: Tensor  # (M,2)
    opacities: Tensor  # (M,)
    albedo: Tensor  # (M,C)
    roughness: Tensor  # (M,1)
    canonical_index: Tensor  # (M,) long
    instance_index: Tensor  # (M,) long


def gaussian_dropout_mask(n: int, rate: float, generator: Optional[torch.Generator] = None,
                          device: torch.device | str = "cpu") -> Tensor:
    """(n,) bool: the canonical surfels KEPT this step (DropGaussian, Park et al. 2025).

    MooMIns drops from G_canon before composition, at a constant rate r_i = 30 %, so every
    instance loses the same surfels — dropping after composition did not regularise (Sec. 4.4).
    At least one surfel is always kept.
    """
    if rate <= 0.0:
        return torch.ones(n, dtype=torch.bool, device=device)
    keep = torch.rand(n, generator=generator).to(device) >= rate
    if not bool(keep.any()):
        keep[torch.randint(n, (1,), generator=generator).item()] = True
    return keep


def compose_instances(
    surfels: ActivatedSurfels,
    R: Tensor,
    t: Tensor,
    kept_instances: Tensor,
    kept_surfels: Optional[Tensor] = None,
    dropout_rate: float = 0.0,
) -> ComposedScene:
    """G_multi = {R_j p_i + t_j, R_j R_i, S_i, alpha_i, d_i, r_i} for j in Q (the paper's Eq. G_multi).

    Args:
        surfels: the activated canonical surfels (N).
        R, t: (J,3,3), (J,3) instance poses T_c_o.
        kept_instances: (Q,) long indices of the instances rendered this step.
        kept_surfels: (N,) bool Gaussian-dropout mask (None: all).
        dropout_rate: r_i; the kept surfels' opacities are scaled by 1/(1 - r_i) as inverted
            dropout does, so the expected opacity is unchanged.
    """
    if kept_surfels is not None:
        surfels = surfels.subset(kept_surfels)
        canonical_ids = torch.nonzero(kept_surfels, as_tuple=False).squeeze(1)
    else:
        canonical_ids = torch.arange(surfels.means.shape[0], device=surfels.means.device)
    n = surfels.means.shape[0]
    q = kept_instances.numel()
    R_q, t_q = R[kept_instances], t[kept_instances]  # (Q,3,3), (Q,3)

    means = torch.einsum("qab,nb->qna", R_q, surfels.means) + t_q[:, None, :]
    pose_quats = matrix_to_quaternion(R_q)  # (Q,4)
    quats = quaternion_multiply(pose_quats[:, None, :].expand(q, n, 4), surfels.quats[None].expand(q, n, 4))
    opacities = surfels.opacities
    if dropout_rate > 0.0:
        opacities = opacities / (1.0 - dropout_rate)

    def tile(x: Tensor) -> Tensor:
        return x[None].expand(q, *x.shape).reshape(q * n, *x.shape[1:])

    return ComposedScene(
        means=means.reshape(q * n, 3),
        quats=quats.reshape(q * n, 4),
        scales=tile(surfels.scales),
        opacities=tile(opacities),
        albedo=tile(surfels.albedo),
        roughness=tile(surfels.roughness),
        canonical_index=tile(canonical_ids),
        instance_index=kept_instances[:, None].expand(q, n).reshape(q * n),
    )
