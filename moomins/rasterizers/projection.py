"""Projection of camera-frame surfels to ray transforms and screen footprints (differentiable).

Shared by every moomins backend: the per-pixel compositing is what differs between them, the
projection is plain torch with autograd. The definitions follow ``base.py``; rotations come from
``moomins.geometry.quaternion_to_matrix`` (any norm, wxyz).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from moomins.geometry import quaternion_to_matrix
from moomins.rasterizers.base import ALPHA_MIN, ndc_from_pixels


@dataclass
class ProjectedSurfels:
    """Surfels ready for compositing. Shapes use M = number of surfels.

    ray_transforms (M,3,3): rows T_u, T_v, T_w of K [s_u t_u, s_v t_v, p] (with the means2d shift).
    normals (M,3): unit normals facing the camera.
    centers (M,2): projected centres in pixels (shifted by means2d, zero-valued shift).
    depths (M,): centre depth p_z.
    opacities (M,): as given.
    rho_cut (M,): 2 ln(255 o): a pair contributes only where rho <= rho_cut (alpha >= 1/255).
    bboxes (M,4) int64: x0, y0, x1, y1 (x1, y1 exclusive), clipped to the image; the pixels
        whose centres can reach alpha >= 1/255. Empty (x0 >= x1) for invisible surfels.
    visible (M,) bool.
    means2d (M,2): NDC centres; a leaf of the graph whose ``.grad`` is the densification signal.
    order (M,) int64: compositing order, ascending centre depth, stable.
    """

    ray_transforms: Tensor
    normals: Tensor
    centers: Tensor
    depths: Tensor
    opacities: Tensor
    rho_cut: Tensor
    bboxes: Tensor
    visible: Tensor
    means2d: Tensor
    order: Tensor


def project_surfels(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    K: Tensor,
    width: int,
    height: int,
    near: float,
    far: float,
) -> ProjectedSurfels:
    """Ray transforms, camera-facing normals, centres and footprint boxes of camera-frame surfels."""
    dtype = means.dtype
    K = K.to(dtype)
    rot = quaternion_to_matrix(quats.to(dtype))
    tangent_u, tangent_v, normal = rot[..., 0], rot[..., 1], rot[..., 2]
    z = means[:, 2]

    # means2d enters as a zero-valued screen-space shift of the centre column of M, so that its
    # gradient is dL/d(centre) for a translation parallel to the image plane, in NDC units.
    centers_ndc = ndc_from_pixels(_project_points(means.detach(), K), width, height)
    means2d = centers_ndc.detach().requires_grad_(True)
    half_size = means.new_tensor([width / 2.0, height / 2.0])
    shift_px = (means2d - means2d.detach()) * half_size
    column_p = means @ K.T + torch.cat([shift_px * z[:, None], torch.zeros_like(z)[:, None]], dim=1)
    column_u = (scales[:, :1] * tangent_u) @ K.T
    column_v = (scales[:, 1:2] * tangent_v) @ K.T
    ray_transforms = torch.stack([column_u, column_v, column_p], dim=-1)  # rows T_u, T_v, T_w
    centers = column_p[:, :2] / z.clamp_min(1e-12)[:, None]

    facing = torch.where((normal * means).sum(-1, keepdim=True) > 0, -1.0, 1.0).to(dtype)
    normals = normal * facing.detach()

    rho_cut = 2.0 * torch.log((255.0 * opacities.detach()).clamp_min(1e-30))
    bboxes = footprint_boxes(ray_transforms.detach(), centers.detach(), rho_cut, width, height)
    visible = (
        (z.detach() > near)
        & (z.detach() < far)
        & (opacities.detach() > ALPHA_MIN)
        & (bboxes[:, 0] < bboxes[:, 2])
        & (bboxes[:, 1] < bboxes[:, 3])
    )
    bboxes = torch.where(visible[:, None], bboxes, torch.zeros_like(bboxes))
    # Stable ascending centre depth: ties keep the lower index first.
    order = torch.sort(z.detach(), stable=True).indices
    return ProjectedSurfels(
        ray_transforms=ray_transforms,
        normals=normals,
        centers=centers,
        depths=z,
        opacities=opacities,
        rho_cut=rho_cut,
        bboxes=bboxes,
        visible=visible,
        means2d=means2d,
        order=order,
    )


def _project_points(points: Tensor, K: Tensor) -> Tensor:
    homogeneous = points @ K.T
    return homogeneous[:, :2] / homogeneous[:, 2:3].clamp_min(1e-12)


def footprint_boxes(
    ray_transforms: Tensor, centers: Tensor, rho_cut: Tensor, width: int, height: int
) -> Tensor:
    """Integer pixel boxes covering every pixel centre where alpha can reach 1/255.

    The 3D part is the image of the splat ellipse u^2 + v^2 <= rho_cut under the homography M:
    its dual conic is Q = M diag(r^2, r^2, -1) M^T, and the tangent lines x = x0 solve
    Q00 - 2 x0 Q02 + x0^2 Q22 = 0, giving centre Q02/Q22 and half-width sqrt(Q02^2 - Q00 Q22)/|Q22|
    (likewise in y). Q22 < 0 exactly when the whole ellipse lies in front of the camera; an
    ellipse reaching behind it projects to an unbounded conic, so its box is the whole image (the
    per-pair depth test then decides). The low-pass disc 2 |d|^2 <= rho_cut adds a circle of
    radius sqrt(rho_cut / 2) around the centre. A one-pixel margin absorbs rounding.
    """
    dtype = ray_transforms.dtype
    r2 = rho_cut.clamp_min(0.0)
    diag = torch.stack([r2, r2, -torch.ones_like(r2)], dim=-1)  # (M,3)
    q = (ray_transforms * diag[:, None, :]) @ ray_transforms.transpose(1, 2)
    q00, q11, q02, q12, q22 = q[:, 0, 0], q[:, 1, 1], q[:, 0, 2], q[:, 1, 2], q[:, 2, 2]
    bounded = q22 < -1e-12 * (q00.abs() + q11.abs() + 1.0)
    q22_safe = torch.where(bounded, q22, -torch.ones_like(q22))
    cx, cy = q02 / q22_safe, q12 / q22_safe
    hx = torch.sqrt((q02 * q02 - q00 * q22_safe).clamp_min(0.0)) / q22_safe.abs()
    hy = torch.sqrt((q12 * q12 - q11 * q22_safe).clamp_min(0.0)) / q22_safe.abs()
    disc = torch.sqrt(r2 / 2.0)
    x_lo = torch.minimum(cx - hx, centers[:, 0] - disc)
    x_hi = torch.maximum(cx + hx, centers[:, 0] + disc)
    y_lo = torch.minimum(cy - hy, centers[:, 1] - disc)
    y_hi = torch.maximum(cy + hy, centers[:, 1] + disc)
    big = float(max(width, height)) * 4.0 + 16.0
    x_lo = torch.where(bounded, x_lo, torch.full_like(x_lo, -big))
    y_lo = torch.where(bounded, y_lo, torch.full_like(y_lo, -big))
    x_hi = torch.where(bounded, x_hi, torch.full_like(x_hi, big))
    y_hi = torch.where(bounded, y_hi, torch.full_like(y_hi, big))
    box = torch.stack(
        [
            torch.floor(x_lo.clamp(-big, big)) - 1,
            torch.floor(y_lo.clamp(-big, big)) - 1,
            torch.floor(x_hi.clamp(-big, big)) + 2,
            torch.floor(y_hi.clamp(-big, big)) + 2,
        ],
        dim=-1,
    )
    box = torch.nan_to_num(box, nan=0.0)
    limits = box.new_tensor([width, height, width, height], dtype=dtype)
    box = torch.minimum(torch.maximum(box, torch.zeros_like(box)), limits)
    empty = (r2 <= 0)[:, None]
    return torch.where(empty, torch.zeros_like(box), box).to(torch.int64)


def ndc_depth(depth: Tensor, near: float, far: float) -> Tensor:
    """2DGS's NDC depth m = far / (far - near) (1 - near / z), used by the distortion."""
    return (far / (far - near)) * (1.0 - near / depth)


__all__ = ["ProjectedSurfels", "project_surfels", "footprint_boxes", "ndc_depth"]
