"""The ``folder`` scene reader: the user's own photo.

Layout of ``data.dir``::

    image.png | image.jpg      the photo (or the file named by data.image)
    camera.json | camera.yaml  K, optional dist and units (see .camera)
    masks/                     optional: one PNG per instance (sorted by name), or one label PNG
    labels.png                 optional, instead of masks/: a label image, 0 = background
    amodal/                    optional: amodal masks with the visible masks' names
                               (for a label image: files named by the label, e.g. 3.png or 000003.png)

Instance ids are the index in the sorted file list, or the label value. Without masks the scene
has ``has_masks=False`` and J = 0 (a segmenter fills them). With ``dist`` the image and the
masks are undistorted (K unchanged). Units are "unknown" unless the camera file says.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
from omegaconf import MISSING

from moomins.errors import ConfigError, SceneError
from moomins.registry import SCENE_READERS
from moomins.scene import MultiInstanceScene

from .camera import find_camera_file, read_camera, undistort_image, undistort_maps, undistort_masks
from .files import find_image, require_dir, require_file
from .images import image_size, read_image, read_label_image, read_mask
from .options import ReaderOptions, check_not_empty, to_schema

_HINT = ("set data.dir to a folder holding image.png (or image.jpg) and camera.json "
         "(or camera.yaml), optionally masks/ and amodal/")
MASK_EXTENSION = ".png"  # masks must be lossless: JPEG noise would move their borders
LABEL_FILE = "labels.png"


@dataclass
class FolderOptions(ReaderOptions):
    """``data=folder``: the user's own photo (the module docstring gives the folder's layout)."""

    reader: str = "folder"
    dir: str = MISSING
    image: Optional[str] = None  # None: the folder's image.(png|jpg)


@SCENE_READERS.register("folder")
def read_folder(cfg: Mapping[str, Any]) -> MultiInstanceScene:
    """Scene reader for the keys of :class:`FolderOptions`."""
    options = to_schema(cfg, FolderOptions, "data")
    check_not_empty("data.dir", options.dir)
    check_not_empty("data.image", options.image)
    return read_folder_scene(options.dir, options.image)


def read_folder_scene(folder: str | Path, image_name: str | None = FolderOptions.image) -> MultiInstanceScene:
    """Read the photo, camera and masks of ``folder`` (see the module docstring)."""
    folder = require_dir(folder, "scene folder", _HINT)
    image_path = _find_photo(folder, image_name)
    camera = read_camera(find_camera_file(folder))
    image = read_image(image_path)
    H, W = image.shape[:2]
    if (camera.width, camera.height) != (None, None) and (camera.width, camera.height) != (W, H):
        raise SceneError(f"{camera.path} is for {camera.width}x{camera.height} images but "
                         f"{image_path} is {W}x{H}: calibrate for this size or rescale K")

    visible, amodal, ids, files = _read_instance_masks(folder, (H, W))
    notes = []
    if camera.dist is not None:
        maps = undistort_maps(camera.K, camera.dist, W, H)
        image = undistort_image(image, maps)
        visible, amodal = undistort_masks(visible, maps), undistort_masks(amodal, maps)
        notes.append(f"undistorted image and masks with {len(camera.dist)} OpenCV coefficients "
                     "(K unchanged)")
    has_masks = visible is not None
    if not has_masks:
        visible = amodal = np.zeros((0, H, W), dtype=bool)
        ids = np.zeros(0, dtype=np.int64)
        notes.append("no masks/ or labels.png: masks must come from a segmenter")
    return MultiInstanceScene(
        image=image,
        K=camera.K,
        visible_masks=visible,
        amodal_masks=amodal,
        instance_ids=ids,
        units=camera.units,
        source=str(folder),
        name=folder.name,
        mask_files=files,
        has_masks=has_masks,
        notes=notes,
    )


def _find_photo(folder: Path, image_name: str | None) -> Path:
    if image_name is not None:
        return require_file(folder / image_name, "data.image names a file that is not there")
    path = find_image(folder, "image", (".png", ".jpg", ".jpeg"))
    if path is None:
        raise SceneError(f"missing file {folder / 'image.png'} (or image.jpg): put the photo "
                         "there or name it with data.image=FILE")
    others = [p for p in folder.iterdir() if p.stem.lower() == "image" and p != path
              and p.suffix.lower() in (".png", ".jpg", ".jpeg")]
    if others:
        raise ConfigError(f"{folder} holds {path.name} and {others[0].name}: choose one with "
                          f"data.image={path.name}")
    return path


def _read_instance_masks(folder: Path, size: tuple[int, int]) -> tuple[Any, Any, Any, Any]:
    """(visible (J,H,W), amodal (J,H,W), ids (J,), file names) or four Nones without masks."""
    masks_dir, top_labels = folder / "masks", folder / LABEL_FILE
    if masks_dir.is_dir() and top_labels.is_file():
        raise ConfigError(f"{folder} has both masks/ and {LABEL_FILE}: keep one of them")
    if top_labels.is_file():
        label_path = top_labels
    elif masks_dir.is_dir():
        files = sorted(p for p in masks_dir.iterdir()
                       if p.is_file() and p.suffix.lower() == MASK_EXTENSION and not p.name.startswith("."))
        if not files:
            raise SceneError(f"{masks_dir} holds no {MASK_EXTENSION} masks: add one per instance "
                             "(or a label image) or remove the folder to segment the photo")
        label_path = files[0] if len(files) == 1 and _is_label_image(files[0]) else None
        if label_path is None:
            return _read_mask_files(folder, files, size)
    else:
        return None, None, None, None
    return _read_labels(folder, label_path, size)


def _is_label_image(path: Path) -> bool:
    """A single PNG is a label image when it is named labels.png or holds several labels."""
    if path.name.lower() == LABEL_FILE:
        return True
    labels, _ = read_label_image(path)
    return len(labels) > 1


def _check_size(mask: np.ndarray, path: Path, size: tuple[int, int]) -> None:
    """``mask`` (H, W) must have the photo's ``size`` (H, W)."""
    if mask.shape[:2] != size:
        raise SceneError(f"mask {path} is {image_size(mask)} but the image is {size[1]}x{size[0]}: "
                         "masks must have the photo's size")


def _read_mask_files(folder: Path, files: list[Path], size: tuple[int, int]) -> tuple[Any, Any, Any, Any]:
    visible = np.zeros((len(files),) + size, dtype=bool)
    for j, path in enumerate(files):
        mask = read_mask(path)
        _check_size(mask, path, size)
        visible[j] = mask
    amodal_dir = folder / "amodal"
    amodal = visible.copy()
    if amodal_dir.is_dir():
        for j, path in enumerate(files):
            amodal_path = require_file(amodal_dir / path.name,
                                       f"amodal/ needs one mask per file in masks/ ({path.name})")
            mask = read_mask(amodal_path)
            _check_size(mask, amodal_path, size)
            amodal[j] = mask
    names = [f"masks/{p.name}" for p in files]
    return visible, amodal, np.arange(len(files), dtype=np.int64), names


def _read_labels(folder: Path, path: Path, size: tuple[int, int]) -> tuple[Any, Any, Any, Any]:
    labels, visible = read_label_image(path)
    _check_size(visible.transpose(1, 2, 0), path, size)
    if not len(labels):
        raise SceneError(f"label image {path} has no instance (every pixel is 0): label the "
                         "instances 1, 2, ... or remove the file to segment the photo")
    relative = path.relative_to(folder)
    names = [f"{relative} label {label}" for label in labels]
    amodal = visible.copy()
    amodal_dir = folder / "amodal"
    if amodal_dir.is_dir():
        by_label = {}
        for p in amodal_dir.iterdir():
            if p.suffix.lower() == MASK_EXTENSION and p.stem.isdigit():
                by_label[int(p.stem)] = p
        for j, label in enumerate(labels):
            if int(label) not in by_label:
                raise SceneError(f"missing file {amodal_dir / f'{label}.png'}: amodal/ needs one "
                                 f"mask per label of {relative}")
            mask = read_mask(by_label[int(label)])
            _check_size(mask, by_label[int(label)], size)
            amodal[j] = mask
    return visible, amodal, labels.astype(np.int64), names
