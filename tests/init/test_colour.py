"""The colour conversions shared by the segmenters and the SfM initialisers (moomins.init.colour)."""

from __future__ import annotations

import numpy as np

from moomins.init.colour import to_lab, to_rgb8


def test_rgb8_rounds_to_the_nearest_level_clips_and_replicates_grey() -> None:
    grey = np.array([[[0.0], [0.5 / 255], [0.499 / 255], [1.2]]], np.float32)  # (1, 4, 1)
    out = to_rgb8(grey)
    assert out.shape == (1, 4, 3) and out.dtype == np.uint8
    assert out[0, :, 0].tolist() == [0, 1, 0, 255] and (out == out[..., :1]).all()
    rgb = np.array([[[0.2, 0.6, 1.0]]], np.float32)
    assert to_rgb8(rgb)[0, 0].tolist() == [51, 153, 255]


def test_lab_of_grey_is_lightness_and_of_colour_has_chroma() -> None:
    grey = np.full((2, 2, 1), 0.25, np.float32)
    assert np.allclose(to_lab(grey), 25.0) and to_lab(grey).shape == (2, 2, 1)
    lab = to_lab(np.array([[[1.0, 0.0, 0.0], [1.0, 1.0, 1.0]]], np.float32))
    assert lab.dtype == np.float32 and lab.shape == (1, 2, 3)
    assert lab[0, 0, 1] > 50 and abs(lab[0, 1, 1]) < 1e-3 and abs(lab[0, 1, 0] - 100.0) < 1e-3
