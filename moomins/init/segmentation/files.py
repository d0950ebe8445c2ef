"""Instance masks from files: a PNG per instance, a label image, or COCO run-length JSON.

Formats (``segmenter=files``, key ``path``; the keys: :class:`FilesOptions`):

- a folder of PNGs: one mask per instance, sorted by name; instance ids are the positions in
  that order (a folder holding only ``labels.png`` is a label image);
- a label image (PNG, 0 = background): one instance per label value, the label is the id;
- a COCO JSON: a list of annotations, or a dict with ``annotations`` (and, optionally, an
  ``image_id`` to pick from several images). ``segmentation`` may be RLE (``counts`` as a list
  of run lengths or COCO's compressed string) or polygons. Ids: the annotation's ``id``, else
  its position.

The COCO RLE decoding follows the format's definition (runs alternate background/foreground,
starting with background, over the image in column-major order; the compressed string packs
each run as 5-bit groups, offset by 48, with a continuation bit 0x20 and the sign in 0x10 of
the last group, runs after the second stored as differences to the run two before).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from omegaconf import MISSING

from moomins.datamodules.readers.images import read_label_image, read_mask
from moomins.errors import SceneError


@dataclass
class FilesOptions:
    """``segmenter=files``: masks from files."""

    name: str = "files"
    path: str = MISSING  # folder | labels.png | masks.json
    amodal: Optional[str] = None  # optional amodal masks, same format and order
    image_id: Optional[int] = None  # COCO: keep only the annotations of this image_id


def decode_rle_counts(counts: str | bytes) -> list[int]:
    """COCO's compressed RLE string → run lengths."""
    if isinstance(counts, bytes):
        counts = counts.decode("ascii")
    runs: list[int] = []
    position = 0
    while position < len(counts):
        value, shift, more = 0, 0, True
        while more:
            if position >= len(counts):
                raise SceneError("a COCO RLE string ends inside a run length: the file is truncated")
            group = ord(counts[position]) - 48
            value |= (group & 0x1F) << (5 * shift)
            more = bool(group & 0x20)
            position += 1
            shift += 1
            if not more and group & 0x10:
                value |= -1 << (5 * shift)  # sign-extend
        if len(runs) > 2:
            value += runs[-2]
        runs.append(value)
    return runs


def decode_rle(rle: dict, height: int, width: int, where: str) -> np.ndarray:
    """A COCO RLE dict (``size`` [h, w], ``counts``) → (H, W) bool."""
    size = rle.get("size")
    if size is None or list(size) != [height, width]:
        raise SceneError(f"{where}: RLE of size {size} but the image is {height}x{width} "
                         "(size is [height, width]); masks must have the image's size")
    counts = rle.get("counts")
    runs = list(counts) if isinstance(counts, list) else decode_rle_counts(counts)
    if any(r < 0 for r in runs) or sum(runs) != height * width:
        raise SceneError(f"{where}: RLE runs sum to {sum(runs)}, not {height * width} pixels")
    flat = np.zeros(height * width, dtype=bool)
    start, value = 0, False
    for run in runs:
        if value:
            flat[start:start + run] = True
        start += run
        value = not value
    return flat.reshape(width, height).T  # column-major


def _polygons(polygons: list, height: int, width: int, where: str) -> np.ndarray:
    """Pixels whose centre lies inside any of the polygons (COCO: continuous coordinates,
    the centre of pixel (u, v) at (u + 0.5, v + 0.5))."""
    from skimage.draw import polygon as fill

    mask = np.zeros((height, width), bool)
    for polygon in polygons:
        points = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
        if len(points) < 3:
            raise SceneError(f"{where}: a polygon needs at least 3 points")
        rows, cols = fill(points[:, 1] - 0.5, points[:, 0] - 0.5, shape=(height, width))
        mask[rows, cols] = True
    return mask


def read_coco(path: Path, height: int, width: int, image_id: int | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Masks (J, H, W), ids (J,) and names from a COCO JSON file."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise SceneError(f"cannot read COCO masks {path}: {error}") from None
    annotations = data.get("annotations", data) if isinstance(data, dict) else data
    if isinstance(annotations, dict):  # a single RLE dict
        annotations = [{"segmentation": annotations}]
    if not isinstance(annotations, list):
        raise SceneError(f"{path}: expected a list of annotations or a dict with 'annotations'")
    if image_id is not None:
        annotations = [a for a in annotations if a.get("image_id") == image_id]
    masks, ids, names = [], [], []
    for index, annotation in enumerate(annotations):
        where = f"{path} annotation {index}"
        segmentation = annotation.get("segmentation", annotation) if isinstance(annotation, dict) else None
        if isinstance(segmentation, dict) and "counts" in segmentation:
            mask = decode_rle(segmentation, height, width, where)
        elif isinstance(segmentation, list):
            mask = _polygons(segmentation, height, width, where)
        else:
            raise SceneError(f"{where}: 'segmentation' must be RLE ({{size, counts}}) or polygons")
        masks.append(mask)
        ids.append(int(annotation.get("id", index)) if isinstance(annotation, dict) else index)
        names.append(f"{path.name} #{ids[-1]}")
    if not masks:
        raise SceneError(f"{path} holds no annotation" + (f" for image_id {image_id}" if image_id is not None else ""))
    return np.stack(masks), np.asarray(ids, np.int64), names


def read_mask_source(path: str | Path, height: int, width: int, image_id: int | None = None,
                     ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Masks (J, H, W) bool, ids (J,) int64 and names from a folder, a label PNG or a COCO JSON."""
    path = Path(path).expanduser()
    if not path.exists():
        raise SceneError(f"segmenter.path={path} does not exist: give a folder of PNG masks, a "
                         "label PNG or a COCO JSON file")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".png" and not p.name.startswith("."))
        if not files:
            raise SceneError(f"{path} holds no PNG mask")
        if len(files) == 1 and files[0].name.lower() == "labels.png":
            return read_mask_source(files[0], height, width)
        masks = []
        for file in files:
            mask = read_mask(file)
            if mask.shape != (height, width):
                raise SceneError(f"mask {file} is {mask.shape[1]}x{mask.shape[0]} but the image is "
                                 f"{width}x{height}")
            masks.append(mask)
        return np.stack(masks), np.arange(len(files), dtype=np.int64), [f.name for f in files]
    if path.suffix.lower() == ".json":
        return read_coco(path, height, width, image_id)
    if path.suffix.lower() == ".png":
        labels, masks = read_label_image(path)
        if masks.shape[1:] != (height, width):
            raise SceneError(f"label image {path} is {masks.shape[2]}x{masks.shape[1]} but the image "
                             f"is {width}x{height}")
        if not len(labels):
            raise SceneError(f"label image {path} has no instance (every pixel is 0)")
        return masks, labels.astype(np.int64), [f"{path.name} label {v}" for v in labels]
    raise SceneError(f"segmenter.path={path}: expected a folder, a .png label image or a .json file")

