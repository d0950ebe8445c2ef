"""Every change of parameters or optimizer state between optimizer steps: typed ops that keep
the Adam state aligned row by row.

Density control, the visual-hull swap, robust instance removal and a pose reset all go through
the ops here; nothing else writes a parameter or a moment between steps.

Surfels. 
Density control changes the number of surfels N between optimiser steps. Every surfel
parameter (``means``, ``quats``, ``log_scales``, ``opacity_logits``, ``albedo``,
``roughness_logits``) lives in its own, equally named parameter group of the one Adam of the
system (``MooMInsSystem.parameter_groups``), and Adam keeps per-row moments (``exp_avg``,
``exp_avg_sq``, and ``max_exp_avg_sq`` with amsgrad) beside each parameter. The four ops here
are the only code that changes N or touches those moments; all of them go through
:func:`_apply`, which for EVERY surfel parameter

1. builds the new tensor (rows kept, rows appended),
2. builds the new moments the same way: kept rows keep their moments, removed rows are dropped,
   appended rows start at ZERO (3DGS's choice in ``cat_tensors_to_optimizer``: a new surfel has
   no history, and copying the parent's moments would push both copies the same way),
3. swaps the new ``nn.Parameter`` into ``surfels.params`` and into its parameter group and moves
   the state to the new parameter object (Adam keys its state by parameter object).

Adam's ``step`` is one scalar per parameter (not per row) and is kept: 3DGS does the same, the
bias correction then treats the new rows as mature (their first updates are small because their
moments are zero).

Surfel ops (gsplat's ``strategy/ops.py`` split, written from the 3DGS/2DGS definitions):
    :func:`duplicate` (clone), :func:`split`, :func:`remove`, :func:`reset_opacity`, and
    :func:`replace_all` (a new initial geometry).

Instances. The poses live in two parameter groups, ``pose_rotation`` (the 6D rotations, (J,6))
and ``pose_translation`` ((J,3)), one row per instance:
    :func:`remove_instances` (robust instance removal takes instances out of play for good) and
    :func:`reset_pose` (instance j gets a new pose, and its rows of Adam's moments restart at
    zero, so that the old pose's momentum does not carry it away again).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from moomins.geometry import matrix_to_rotation_6d, quaternion_to_matrix
from moomins.models.poses import InstancePoses
from moomins.models.surfels import PARAMETER_NAMES, CanonicalSurfels

# Split children: 2DGS / 3DGS sample N = 2 children and divide the scales by 0.8 N = 1.6.
SPLIT_CHILDREN = 2
SPLIT_SCALE_DIVISOR = 1.6


def parameter_group(optimizer: torch.optim.Optimizer, name: str) -> dict:
    """The parameter group named ``name``; it holds exactly one parameter (a surfel tensor, the
    instances' rotations or translations)."""
    for group in optimizer.param_groups:
        if group.get("name") == name:
            if len(group["params"]) != 1:
                raise ValueError(f"parameter group {name!r} must hold exactly one parameter, "
                                 f"holds {len(group['params'])}")
            return group
    raise KeyError(f"optimizer has no parameter group named {name!r}; groups: "
                   f"{[g.get('name') for g in optimizer.param_groups]}")


def _apply(
    surfels: CanonicalSurfels,
    optimizer: Optional[torch.optim.Optimizer],
    keep: Tensor,
    appended: Optional[dict[str, Tensor]] = None,
) -> None:
    """Keep the rows where ``keep`` (N,) bool is True, then append ``appended`` rows (all names).

    The result for every parameter is ``cat([param[keep], appended[name]])``, for every per-row
    state tensor ``cat([state[keep], zeros])``. ``optimizer`` may be None (no state to keep).
    """
    n = surfels.n
    keep = keep.to(device=surfels.params["means"].device, dtype=torch.bool)
    if tuple(keep.shape) != (n,):
        raise ValueError(f"keep must have shape ({n},), got {tuple(keep.shape)}")
    n_new = 0 if appended is None else int(next(iter(appended.values())).shape[0])
    if appended is not None:
        if set(appended) != set(PARAMETER_NAMES):
            raise ValueError(f"appended rows need all of {PARAMETER_NAMES}, got {sorted(appended)}")
        for name, rows in appended.items():
            expected = (n_new,) + tuple(surfels.params[name].shape[1:])
            if tuple(rows.shape) != expected:
                raise ValueError(f"appended {name} must have shape {expected}, got {tuple(rows.shape)}")

    def rows(old: Tensor, new_rows: Optional[Tensor]) -> Tensor:
        kept = old[keep]
        if n_new == 0:
            return kept.clone()
        return torch.cat([kept, new_rows.to(dtype=old.dtype, device=old.device)], dim=0)

    old_params = {name: surfels.params[name] for name in PARAMETER_NAMES}
    surfels.replace({
        name: rows(old_params[name].detach(), None if appended is None else appended[name].detach())
        for name in PARAMETER_NAMES
    })
    if optimizer is None:
        return
    for name in PARAMETER_NAMES:
        old, new = old_params[name], surfels.params[name]
        group = parameter_group(optimizer, name)
        if group["params"][0] is not old:
            raise ValueError(f"optimizer group {name!r} does not hold surfels.params[{name!r}]: "
                             "was the surfel tensor replaced outside moomins.models.optim_ops?")
        group["params"][0] = new
        state = optimizer.state.pop(old, None)
        if state is None:
            continue  # no step taken yet: nothing to align
        moved = {}
        for key, value in state.items():
            if torch.is_tensor(value) and value.dim() > 0 and value.shape[0] == n and value.shape == old.shape:
                moved[key] = rows(value, torch.zeros((n_new,) + tuple(value.shape[1:]),
                                                     dtype=value.dtype, device=value.device))
            else:
                moved[key] = value  # Adam's scalar step (and any other non-row entry) is kept
        optimizer.state[new] = moved


def replace_all(surfels: CanonicalSurfels, optimizer: Optional[torch.optim.Optimizer],
                tensors: dict[str, Tensor]) -> None:
    """Swap in a whole new set of surfels (e.g. a new initial geometry); moments restart at zero."""
    keep = torch.zeros(surfels.n, dtype=torch.bool, device=surfels.params["means"].device)
    _apply(surfels, optimizer, keep, tensors)


def duplicate(surfels: CanonicalSurfels, optimizer: Optional[torch.optim.Optimizer], mask: Tensor) -> None:
    """Clone the surfels where ``mask`` (N,) is True: exact copies appended at the end (3DGS clone).

    The copy sits on its original; the two separate as their gradients differ (the copies get zero
    Adam moments, the originals keep theirs).
    """
    mask = mask.bool()
    copies = {name: surfels.params[name].detach()[mask] for name in PARAMETER_NAMES}
    _apply(surfels, optimizer, torch.ones_like(mask), copies)


def split(
    surfels: CanonicalSurfels,
    optimizer: Optional[torch.optim.Optimizer],
    mask: Tensor,
    generator: Optional[torch.Generator] = None,
    children: int = SPLIT_CHILDREN,
    scale_divisor: float = SPLIT_SCALE_DIVISOR,
) -> None:
    """Split the surfels where ``mask`` is True into ``children`` smaller ones; the originals go.

    2DGS's rule (3DGS with a flat third axis): child centres are drawn from the surfel itself,
    p + R (s_u e_u, s_v e_v, 0)^T with e ~ N(0, 1), i.e. in its tangent plane with zero spread along
    the normal; scales are divided by 1.6; rotation, opacity, albedo and roughness are copied.
    Children are appended at the end (in the order child 0 of every split surfel, then child 1, …).
    """
    mask = mask.bool()
    p = {name: surfels.params[name].detach()[mask] for name in PARAMETER_NAMES}
    k = int(mask.sum())
    scales = torch.exp(p["log_scales"])  # (k,2)
    tangents = quaternion_to_matrix(p["quats"])[..., :2]  # (k,3,2): t_u, t_v
    noise = torch.randn((children, k, 2), generator=generator, dtype=scales.dtype).to(scales.device)
    offsets = torch.einsum("kab,ckb->cka", tangents, noise * scales[None])  # (children,k,3)
    new = {name: p[name].repeat((children,) + (1,) * (p[name].dim() - 1)) for name in PARAMETER_NAMES}
    new["means"] = (p["means"][None] + offsets).reshape(children * k, 3)
    new["log_scales"] = (p["log_scales"] - torch.log(torch.tensor(float(scale_divisor)))).repeat(children, 1)
    _apply(surfels, optimizer, ~mask, new)


def remove(surfels: CanonicalSurfels, optimizer: Optional[torch.optim.Optimizer], mask: Tensor) -> None:
    """Delete the surfels where ``mask`` is True (their rows of every parameter and moment)."""
    _apply(surfels, optimizer, ~mask.bool())


def reset_opacity(surfels: CanonicalSurfels, optimizer: Optional[torch.optim.Optimizer], value: float = 0.01) -> None:
    """Clamp every opacity to at most ``value`` and zero the opacity group's Adam moments (3DGS).

    N does not change. The moments are zeroed because they were accumulated for the old, larger
    opacities; 3DGS's ``reset_opacity`` replaces them by zeros too.
    """
    logits = surfels.params["opacity_logits"]
    ceiling = float(torch.logit(torch.tensor(float(value))))
    with torch.no_grad():
        logits.clamp_(max=ceiling)
    if optimizer is None:
        return
    state = optimizer.state.get(logits)
    if state:
        for key, entry in state.items():
            if torch.is_tensor(entry) and entry.shape == logits.shape:
                entry.zero_()


def remove_instances(poses: InstancePoses, indices: Tensor | list[int]) -> None:
    """Take the instances ``indices`` out of play permanently (their poses and moments stay, unused)."""
    poses.remove(indices)


def reset_pose(poses: InstancePoses, optimizer: Optional[torch.optim.Optimizer], j: int, R: Tensor,
               t: Tensor) -> None:
    """Give instance ``j`` the pose T_c_o = (R (3,3), t (3,)) and zero its rows of the pose moments.

    The other instances' rows, and Adam's step counts, are untouched.
    """
    with torch.no_grad():
        poses.rot6d[j] = matrix_to_rotation_6d(R.to(poses.rot6d))
        poses.trans[j] = t.to(poses.trans) / poses.trans_scale
    if optimizer is None:
        return
    for name, param in (("pose_rotation", poses.rot6d), ("pose_translation", poses.trans)):
        group = parameter_group(optimizer, name)
        if group["params"][0] is not param:
            raise ValueError(f"optimizer group {name!r} does not hold the poses' parameter")
        for key, entry in optimizer.state.get(param, {}).items():
            if torch.is_tensor(entry) and entry.shape == param.shape:
                entry[j] = 0.0


def set_translations(poses: InstancePoses, t_scaled: Tensor) -> None:
    """Give every instance the translation ``t_scaled`` (J,3), in the units of ``poses.trans``
    (scene units / ``trans_scale``). Adam's moments are left as they are: the callers move poses by
    small amounts (:mod:`moomins.strategy.depth_search`), where the gradients' statistics still hold;
    a pose replaced outright goes through :func:`reset_pose`."""
    with torch.no_grad():
        poses.trans.copy_(t_scaled.to(poses.trans))


def match_state_layouts(optimizer: torch.optim.Optimizer) -> int:
    """Give every per-element state tensor (Adam's moments) its parameter's memory layout; returns how
    many were copied.

    The fused Adam of the system reads a parameter, its gradient and its moments as flat memory,
    element by element, so they must share the parameter's strides (autograd gives gradients that
    layout). A parameter held permuted (the light probes' sites) gets moments of its layout when
    Adam creates them, but a checkpoint written with another layout brings its own: call this once
    the optimizer state is restored.
    """
    copied = 0
    for group in optimizer.param_groups:
        for param in group["params"]:
            state = optimizer.state.get(param, {})
            for key, value in state.items():
                if torch.is_tensor(value) and value.shape == param.shape and value.stride() != param.stride():
                    state[key] = torch.empty_like(param, dtype=value.dtype).copy_(value)
                    copied += 1
    return copied


def check_aligned(surfels: CanonicalSurfels, optimizer: torch.optim.Optimizer) -> None:
    """Raise if any surfel group does not hold its parameter or a moment's shape differs from it."""
    for name in PARAMETER_NAMES:
        param = surfels.params[name]
        group = parameter_group(optimizer, name)
        if group["params"][0] is not param:
            raise AssertionError(f"group {name!r} does not hold surfels.params[{name!r}]")
        for key, entry in optimizer.state.get(param, {}).items():
            if torch.is_tensor(entry) and entry.dim() > 0 and entry.shape != param.shape:
                raise AssertionError(f"state {name}.{key} has shape {tuple(entry.shape)}, param {tuple(param.shape)}")


__all__ = ["duplicate", "split", "remove", "reset_opacity", "replace_all", "remove_instances", "reset_pose", "set_translations",
           "check_aligned", "match_state_layouts", "parameter_group", "SPLIT_CHILDREN", "SPLIT_SCALE_DIVISOR"]
