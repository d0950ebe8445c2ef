"""BOP object models: finding ``obj_{id:06d}.ply``, loading it, and its models_info entry.

Models are in the dataset's units (BOP: mm) and are not rescaled. Vertex colours and textures
(``comment TextureFile`` + per-vertex ``texture_u/v``) are whatever trimesh reads; a texture is
optional, the geometry is what the evaluation needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from moomins.errors import SceneError
from moomins.scene import ContinuousSymmetry

from .files import read_json, require_dir


@dataclass
class ObjectModel:
    """What a BOP model folder says about one object (all in the model's units)."""

    mesh: Any = None
    diameter: float | None = None
    symmetries: list[np.ndarray] = field(default_factory=list)
    continuous_symmetries: list[ContinuousSymmetry] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def model_file_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}.ply"


def candidate_model_dirs(scene_dir: Path) -> list[Path]:
    """Where BOP keeps models for a scene folder DATASET/SPLIT/SCENE, in the order searched:
    SCENE/models, SPLIT/models, then DATASET/models* with plain ``models`` first and the
    decimated ``*_eval`` variants last (they lack colour)."""
    dirs = [scene_dir / "models", scene_dir.parent / "models"]
    dataset = scene_dir.parent.parent
    if dataset.is_dir():
        found = [p for p in dataset.iterdir() if p.is_dir() and p.name.startswith("models")]
        found.sort(key=lambda p: (p.name != "models", p.name.endswith("_eval"), p.name))
        dirs += found
    unique: list[Path] = []
    for d in dirs:
        if d not in unique:
            unique.append(d)
    return unique


def load_object_model(scene_dir: Path, obj_id: int, models_dir: str | None) -> ObjectModel:
    """The model of ``obj_id`` from ``models_dir`` (must exist) or the first candidate folder
    holding it; no model anywhere gives an empty ObjectModel with a note (GT mesh None)."""
    name = model_file_name(obj_id)
    if models_dir is not None:
        folder = require_dir(models_dir, "models folder", "set data.models_dir to the folder "
                             f"holding {name} (or to null to search the BOP layout)")
        if not (folder / name).is_file():
            raise SceneError(f"missing file {folder / name}: data.models_dir has no model of "
                             f"obj_id {obj_id}")
    else:
        candidates = candidate_model_dirs(scene_dir)
        folder = next((d for d in candidates if (d / name).is_file()), None)
        if folder is None:
            looked = ", ".join(str(d) for d in candidates)
            return ObjectModel(notes=[f"no model {name} found (looked in {looked}): GT mesh "
                                      "unavailable; set data.models_dir to evaluate the shape"])
    model = ObjectModel(mesh=load_mesh(folder / name))
    _read_models_info(folder, obj_id, model)
    return model


def load_mesh(path: Path) -> Any:
    """A trimesh.Trimesh from a PLY file; unreadable or face-less files raise SceneError."""
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as error:  # trimesh raises many types for malformed files
        raise SceneError(f"cannot read model {path}: {error} (re-export it as PLY)") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneError(f"model {path} has no triangles: a mesh (not a point cloud) is needed")
    return mesh


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (N, 3), computed on the convex hull."""
    from scipy.spatial import ConvexHull, QhullError

    points = np.asarray(vertices, dtype=np.float64)
    try:
        points = points[ConvexHull(points).vertices]
    except (QhullError, ValueError):  # flat or tiny point sets: use them all
        pass
    best = 0.0
    for start in range(0, len(points), 1024):  # chunks keep memory at 1024 × N distances
        block = points[start:start + 1024]
        best = max(best, float(np.sqrt(((block[:, None] - points[None]) ** 2).sum(-1)).max()))
    return best


def _read_models_info(folder: Path, obj_id: int, model: ObjectModel) -> None:
    info_path = folder / "models_info.json"
    entry = None
    if info_path.is_file():
        info = read_json(info_path)
        if not isinstance(info, dict):
            raise SceneError(f"{info_path} must map object ids to their info")
        entry = info.get(str(obj_id))
    if entry is None:
        model.diameter = mesh_diameter(model.mesh.vertices)
        model.notes.append(f"no models_info.json entry for obj_id {obj_id} in {folder}: "
                           "diameter computed from the mesh, symmetries unknown")
        return
    try:
        model.diameter = float(entry["diameter"]) if "diameter" in entry else mesh_diameter(model.mesh.vertices)
        for flat in entry.get("symmetries_discrete", []):
            model.symmetries.append(np.asarray(flat, dtype=np.float64).reshape(4, 4))
        for sym in entry.get("symmetries_continuous", []):
            model.continuous_symmetries.append(ContinuousSymmetry(
                axis=np.asarray(sym["axis"], dtype=np.float64).reshape(3),
                offset=np.asarray(sym.get("offset", [0, 0, 0]), dtype=np.float64).reshape(3),
            ))
    except (KeyError, TypeError, ValueError) as error:
        raise SceneError(f"{info_path}: malformed entry for obj_id {obj_id} ({error}): "
                         "diameter is a number, symmetries_discrete a list of 16 numbers, "
                         "symmetries_continuous a list of {axis, offset}") from None
