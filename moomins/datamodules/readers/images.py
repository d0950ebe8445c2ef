"""Image, mask and label-image files → numpy arrays in moomins' conventions.

* Images become (H, W, C) float32 in [0, 1]: 8-bit values are divided by 255, 16-bit by 65535.
  Grey files (grey PNG/JPEG/TIFF, grey+alpha PNG) stay C = 1; colour files become RGB (C = 3);
  alpha is dropped. EXIF orientation is ignored on purpose: K is calibrated for the sensor's
  pixel grid, not for a rotated view of it.
* Masks become (H, W) bool: any non-zero pixel of a lossless file is inside (BOP masks are
  0/255; 0/1 masks work too); lossy JPEG masks are thresholded at half range because their
  compression noise would otherwise leak into the background.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from moomins.errors import SceneError

_LOSSY = (".jpg", ".jpeg")
# PNG colour types (IHDR byte 25) of grey files; OpenCV expands grey+alpha to BGRA.
_PNG_GREY_TYPES = (0, 4)


def _read_raw(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise SceneError(f"missing {what} {path}: the folder is incomplete")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise SceneError(
            f"cannot read {what} {path}: not a valid PNG/JPEG/TIFF image (re-export it)"
        )
    return raw


def _png_is_grey(path: Path) -> bool:
    with open(path, "rb") as stream:
        header = stream.read(26)
    return header[:8] == b"\x89PNG\r\n\x1a\n" and len(header) == 26 and header[25] in _PNG_GREY_TYPES


def _scale(raw: np.ndarray, path: Path) -> np.ndarray:
    if raw.dtype == np.uint8:
        return raw.astype(np.float32) / np.float32(255.0)
    if raw.dtype == np.uint16:
        return raw.astype(np.float32) / np.float32(65535.0)
    if np.issubdtype(raw.dtype, np.floating):
        # Float TIFFs are taken as already in [0, 1]; out-of-range values would break the losses.
        image = raw.astype(np.float32)
        if not np.isfinite(image).all() or image.min() < 0 or image.max() > 1:
            raise SceneError(f"float image {path} has values outside [0, 1]: save it as 8/16-bit")
        return image
    raise SceneError(f"image {path} has unsupported pixel type {raw.dtype}: save it as 8/16-bit")


def read_image(path: Path) -> np.ndarray:
    """The image file ``path`` as (H, W, C) float32 in [0, 1], C = 1 (grey) or 3 (RGB)."""
    raw = _read_raw(path, "image")
    if raw.ndim == 2:
        raw = raw[:, :, None]
    elif raw.shape[2] == 4:
        # Grey+alpha PNGs arrive as four channels: keep the grey one so C = 1 survives.
        raw = raw[:, :, :1] if _png_is_grey(path) else cv2.cvtColor(raw, cv2.COLOR_BGRA2RGB)
    elif raw.shape[2] == 3:
        raw = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    elif raw.shape[2] == 2:
        raw = raw[:, :, :1]
    elif raw.shape[2] != 1:
        raise SceneError(f"image {path} has {raw.shape[2]} channels: save it as grey or RGB")
    return np.ascontiguousarray(_scale(raw, path))


def read_mask(path: Path) -> np.ndarray:
    """The mask file ``path`` as (H, W) bool (see the module docstring for the threshold)."""
    raw = _read_raw(path, "mask")
    if raw.ndim == 3:
        raw = raw[:, :, :3].max(axis=2)  # a mask saved as colour: any channel counts
    if path.suffix.lower() in _LOSSY:
        return raw >= (np.iinfo(raw.dtype).max + 1) // 2 if raw.dtype.kind == "u" else raw >= 0.5
    return raw > 0


def read_label_image(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A label image → (labels (J,) int64 ascending, masks (J, H, W) bool); 0 is background.

    Single-channel files use their values as labels. Colour files (a palette PNG, a colour-coded
    segmentation) give one instance per distinct colour, black being background, numbered
    1..J in the order of their packed RGB value.
    """
    raw = _read_raw(path, "label image")
    if path.suffix.lower() in _LOSSY:
        raise SceneError(f"label image {path} is a JPEG, whose compression mixes labels: save it as PNG")
    if raw.ndim == 3:
        colour = raw[:, :, :3].astype(np.int64)
        if (colour == colour[:, :, :1]).all():
            raw = raw[:, :, 0]
        else:
            packed = (colour[:, :, 2] << 16) | (colour[:, :, 1] << 8) | colour[:, :, 0]
            values, raw = np.unique(packed, return_inverse=True)
            raw = raw.reshape(packed.shape)
            if values[0] != 0:  # no black background: every colour is an instance
                raw = raw + 1
    labels = np.unique(raw)
    labels = labels[labels != 0].astype(np.int64)
    masks = raw[None, :, :] == labels[:, None, None]
    return labels, masks


def image_size(array: np.ndarray) -> str:
    """'WxH' of an (H, W, ...) array, for messages."""
    return f"{array.shape[1]}x{array.shape[0]}"
