"""Colour conversions shared by the segmenters and the SfM initialisers.

:func:`to_lab`: the colour space the classical segmenter and the SfM features compare colours
in. Lab separates lightness (L, which shading changes) from chroma (a, b, which tells an
object's faces and the support apart), so both the background model and the features' colour
layouts work in it. :func:`to_rgb8`: the 8-bit RGB that SAM 3 and COLMAP's own feature
extraction (``init=sfm_plain``) read.
"""

from __future__ import annotations

import cv2
import numpy as np


def to_lab(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) Lab (L 0..100) of an RGB image in [0, 1], (H, W, 1) L of a grey one; float32."""
    if image.shape[2] == 1:
        return (image * 100.0).astype(np.float32)
    return cv2.cvtColor(np.ascontiguousarray(image, dtype=np.float32), cv2.COLOR_RGB2LAB)


def to_rgb8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image in [0, 1] (H, W, 3) or (H, W, 1) (grey replicated),
    rounded to the nearest level."""
    rgb = image if image.shape[2] == 3 else np.repeat(image, 3, axis=2)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
