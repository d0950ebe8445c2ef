"""The colour space the segmenter and the SfM features compare colours in: CIE Lab.

Lab separates lightness (L, which shading changes) from chroma (a, b, which tells an object's
faces and the support apart), so both the classical segmenter's background model and the
features' colour layouts work in it.
"""

from __future__ import annotations

import cv2
import numpy as np


def to_lab(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) Lab (L 0..100) of an RGB image in [0, 1], (H, W, 1) L of a grey one; float32."""
    if image.shape[2] == 1:
        return (image * 100.0).astype(np.float32)
    return cv2.cvtColor(np.ascontiguousarray(image, dtype=np.float32), cv2.COLOR_RGB2LAB)
