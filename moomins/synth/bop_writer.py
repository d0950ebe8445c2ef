"""Writing a synthetic scene in the BOP layout (one scene, image id 0, obj_id 1).

Layout under the scene folder::

    scene_camera.json  scene_gt.json  scene_gt_info.json  synth.json
    rgb/000000.png  depth/000000.png  mask/000000_{gt:06d}.png  mask_visib/000000_{gt:06d}.png
    models/obj_000001.ply  models/obj_000001.png (textured objects)  models/models_info.json

The folder is assembled in a hidden sibling and renamed into place at the end, so a scene
folder that exists is always complete (``synth.json`` is written last inside it, too).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from plyfile import PlyData, PlyElement

from moomins.errors import ConfigError
from moomins.synth.model import ObjectModel

OBJ_ID = 1
IM_ID = 0


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9.eE,\s]+?)\s+\]")


def _dump(path: Path, obj: Any) -> None:
    """JSON with one object field per line but number lists (K, R, t, bboxes) on one line."""
    text = json.dumps(obj, indent=1)
    text = _NUMBER_LIST.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text)
    path.write_text(text + "\n")


def _imwrite(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = img[..., ::-1]  # OpenCV writes BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise ConfigError(f"could not write {path}")


def check_out(out: Path, overwrite: bool) -> None:
    """Refuse early (before any rendering) an ``out`` that would be clobbered or is not a folder."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out={out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"out={out} exists and is not empty; pass overwrite=true to replace it")


@contextmanager
def staging(out: Path, overwrite: bool) -> Iterator[Path]:
    """A temporary sibling folder of ``out`` that replaces ``out`` when the block succeeds."""
    check_out(out, overwrite)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir(parents=True)
    except OSError as e:
        raise ConfigError(f"cannot write out={out}: {e.strerror or e}") from None
    try:
        yield tmp
        if out.is_dir() and any(out.iterdir()):
            old = out.parent / f".{out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            if out.is_dir():
                out.rmdir()
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_model(models_dir: Path, model: ObjectModel) -> Path | None:
    """models/obj_000001.ply (mm) and models_info.json; returns the texture PNG path or None.

    Textured models carry per-vertex ``texture_u, texture_v`` and name their texture in the
    header (``comment TextureFile obj_000001.png``) as BOP models do; untextured ones carry
    constant per-vertex colours.
    """
    models_dir.mkdir(parents=True, exist_ok=True)
    V, N = model.vertices.astype(np.float32), model.normals.astype(np.float32)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    tex_path = None
    comments = ["moomins synthetic object " + model.name]
    if model.uv is not None and model.texture is not None:
        fields += [("texture_u", "f4"), ("texture_v", "f4")]
        tex_path = models_dir / f"obj_{OBJ_ID:06d}.png"
        _imwrite(tex_path, model.texture)
        comments.append(f"TextureFile {tex_path.name}")
    else:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.zeros(len(V), dtype=fields)
    for i, k in enumerate("xyz"):
        vert[k] = V[:, i]
        vert["n" + k] = N[:, i]
    if tex_path is not None:
        vert["texture_u"], vert["texture_v"] = model.uv[:, 0], model.uv[:, 1]
    else:
        srgb = _linear_to_srgb8(np.broadcast_to(model.colour, (len(V), 3)))
        vert["red"], vert["green"], vert["blue"] = srgb[:, 0], srgb[:, 1], srgb[:, 2]
    face = np.zeros(len(model.faces), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = model.faces
    ply = PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")], text=False,
                  byte_order="<", comments=comments)
    ply.write(str(models_dir / f"obj_{OBJ_ID:06d}.ply"))

    lo, hi = model.vertices.min(0), model.vertices.max(0)
    info = {
        "diameter": model.diameter,
        "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
        "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2]),
    }
    # Written even when empty: the textures break the die's and the box's geometric
    # symmetries, and the nut's hexagon breaks the bore's continuous one.
    info["symmetries_discrete"] = [(np.round(T, 12) + 0.0).ravel().tolist() for T in model.symmetries_discrete]
    info["symmetries_continuous"] = list(model.symmetries_continuous)
    _dump(models_dir / "models_info.json", {str(OBJ_ID): info})
    return tex_path


def _linear_to_srgb8(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.rint(s * 255).astype(np.uint8)


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def write_scene(scene_dir: Path, K: np.ndarray, depth_scale: float,
                poses: list[tuple[np.ndarray, np.ndarray]], rgb_linear: np.ndarray, depth_mm: np.ndarray,
                amodal: np.ndarray, visible: np.ndarray) -> None:
    """The image, depth, masks and the three scene JSON files.

    rgb_linear (H,W,3) linear RGB (written as 8-bit sRGB); depth_mm (H,W) camera z in mm (0 =
    no surface), written as uint16 depth_mm / depth_scale; amodal, visible (J,H,W) bool.
    """
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    _imwrite(scene_dir / "rgb" / f"{IM_ID:06d}.png", _linear_to_srgb8(rgb_linear))
    d = np.rint(depth_mm / depth_scale)
    if d.max() > np.iinfo(np.uint16).max:
        raise ConfigError(
            f"depth up to {depth_mm.max():.0f} mm does not fit 16 bits at depth_scale={depth_scale}; "
            "raise depth_scale="
        )
    _imwrite(scene_dir / "depth" / f"{IM_ID:06d}.png", d.astype(np.uint16))
    gt, info = [], []
    for j, (R, t) in enumerate(poses):
        _imwrite(scene_dir / "mask" / f"{IM_ID:06d}_{j:06d}.png", amodal[j].astype(np.uint8) * 255)
        _imwrite(scene_dir / "mask_visib" / f"{IM_ID:06d}_{j:06d}.png", visible[j].astype(np.uint8) * 255)
        gt.append({"cam_R_m2c": [float(v) for v in np.asarray(R).ravel()],
                   "cam_t_m2c": [float(v) for v in np.asarray(t).ravel()], "obj_id": OBJ_ID})
        n_all, n_vis = int(amodal[j].sum()), int(visible[j].sum())
        info.append({
            "bbox_obj": _bbox(amodal[j]), "bbox_visib": _bbox(visible[j]),
            "px_count_all": n_all, "px_count_valid": int((amodal[j] & (depth_mm > 0)).sum()),
            "px_count_visib": n_vis, "visib_fract": float(n_vis / n_all) if n_all else 0.0,
        })
    cam = {"cam_K": [float(v) for v in np.asarray(K).ravel()], "depth_scale": float(depth_scale)}
    _dump(scene_dir / "scene_camera.json", {str(IM_ID): cam})
    _dump(scene_dir / "scene_gt.json", {str(IM_ID): gt})
    _dump(scene_dir / "scene_gt_info.json", {str(IM_ID): info})
