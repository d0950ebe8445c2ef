"""The depth flip (moomins.init.sfm.depth_flip) on a synthetic model with known truth."""

from __future__ import annotations

import numpy as np

from moomins.init.sfm.depth_flip import (FlipOptions, front_fraction, mirror_model, observed_front_fraction,
                                         resolve_model_flip)
from moomins.init.sfm.reconstruction import project
from tests.init.sfm.world import H, K, W, make_world, relative_errors


def test_the_mirror_explains_the_images_but_sees_the_far_side() -> None:
    model, features = make_world()
    mirror = mirror_model(model)
    for j in model.R:
        sel = model.obs_instance == j
        uv, z = project(K, mirror.R[j], mirror.t[j], mirror.points[model.obs_point[sel]])
        assert (z > 0).all() and np.abs(uv - features[j].xy[model.obs_keypoint[sel]]).max() < 2.0
        assert np.allclose(mirror.R[j] @ mirror.R[j].T, np.eye(3)) and np.linalg.det(mirror.R[j]) > 0
    f, fm = front_fraction(model), front_fraction(mirror)
    assert min(f.values()) > 0.9 and max(fm.values()) < 0.1
    assert relative_errors(model, mirror).max() > 20  # the mirror's poses are really different


def test_resolve_model_flip_returns_the_true_side_from_either_start() -> None:
    model, features = make_world()
    for start in (model, mirror_model(model)):
        chosen, decision = resolve_model_flip(start, K, W, H, features, FlipOptions().margin)
        assert decision.evidence == "visibility"
        assert relative_errors(model, chosen).max() < 1e-6
        assert observed_front_fraction(chosen) > 0.9
