"""PnP registration (moomins.init.sfm.pnp) against a synthetic model with known truth."""

from __future__ import annotations

import numpy as np

from moomins.geometry import rotation_angle_deg
from moomins.init.sfm.pnp import PnPOptions, PointIndex, register
from tests.init.sfm.world import H, K, W, make_world


def test_pnp_registers_an_instance_against_the_model() -> None:
    model, features = make_world()
    held_out = 5
    known = model.drop_instances({held_out})
    registration = register(features[held_out], PointIndex(known, features), known, K, W, H,
                            PnPOptions(context_max=None))
    assert registration is not None and registration.inliers >= 50
    assert rotation_angle_deg(registration.R @ model.R[held_out].T) < 0.5
    assert np.linalg.norm(registration.t - model.t[held_out]) < 0.3
