"""COLMAP (pycolmap) as the incremental mapper of the instances' virtual cameras.

Every instance is one image of ONE shared PINHOLE camera with the photo's K, held fixed (the
photo is calibrated; refining focal length from objects 4-6 degrees wide only absorbs the
weak-perspective ambiguity). Keypoints come from :mod:`moomins.init.sfm.features` in full-frame
coordinates and matches from :mod:`moomins.init.sfm.matching`; they are written into a fresh
database, verified with COLMAP's two-view geometry (essential / fundamental / homography),
and mapped with the incremental pipeline. Every model COLMAP returns is kept.

Mapper options (:func:`mapper_options`, the configurable ones in :class:`MapperSettings`), each
changed from COLMAP's default for a reason:

- ``ba_refine_focal_length``, ``ba_refine_extra_params``, ``abs_pose_refine_*`` = False: K is
  known; PINHOLE has no extra parameters anyway.
- ``min_model_size`` = 3 (default 10): objects lying upside up and upside down form separate
  view groups; the default silently drops the smaller ones.
- ``init_min_num_inliers`` = 30 (100), ``abs_pose_min_num_inliers`` = 12 (30),
  ``min_num_matches`` = 8 (15): an instance of 40-70 px has 300 original keypoints in all.
- ``ignore_two_view_tracks`` = False (True): with a few dozen images most points are seen twice.
- ``random_seed`` = the run's seed (also for the two-view RANSAC) and one thread: runs are
  reproducible. Under weak perspective some seeds end in a mirrored or distorted model;
  :class:`MapperSession` maps one database several times so that the caller can choose
  (``init=sfm`` keeps the first run that passes the visibility test of :mod:`.depth_flip`).

:func:`fixed_camera_options` (``init=sfm_plain``, the paper's variant, and the base of
:func:`mapper_options`) keeps COLMAP's defaults except what a fixed calibrated camera requires
(the focal length and extra parameters are not refined), the seed, the thread count and
``min_model_size``.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from moomins.errors import BackendUnavailableError
from moomins.init.sfm.features import InstanceFeatures
from moomins.init.sfm.reconstruction import COLMAP_OFFSET, SfMModel, colmap_camera, from_reconstruction, instance_name


def import_pycolmap() -> Any:
    """The pycolmap module; BackendUnavailableError saying what to do when it is missing."""
    try:
        import pycolmap
    except ImportError:
        raise BackendUnavailableError("init=sfm needs pycolmap (pip install pycolmap); or use "
                                      "init=gt_noise on a scene with ground truth") from None
    return pycolmap


@dataclass
class MapperSettings:
    """``init.mapper``: the options of :func:`mapper_options` that the configs expose (COLMAP's
    defaults in parentheses; the module docstring says why each differs)."""

    min_model_size: int = 3  # (10)
    init_min_num_inliers: int = 30  # (100)
    abs_pose_min_num_inliers: int = 12  # (30)
    min_num_matches: int = 8  # (15)
    init_min_tri_angle: float = 16.0  # degrees (16)
    ignore_two_view_tracks: bool = False  # (True)


def fixed_camera_options(min_model_size: int, seed: int) -> Any:
    """IncrementalPipelineOptions with COLMAP's defaults but for a fixed calibrated camera, every
    model kept down to ``min_model_size`` instances, the run's seed and one thread."""
    pycolmap = import_pycolmap()
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = False
    options.ba_refine_extra_params = False
    options.ba_refine_principal_point = False
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    options.extract_colors = False  # colours come from the photo (features), not image files
    options.multiple_models = True
    options.min_model_size = int(min_model_size)
    options.random_seed = int(seed)
    options.num_threads = 1
    options.mapper.random_seed = int(seed)
    options.mapper.num_threads = 1
    return options


def mapper_options(settings: MapperSettings, seed: int) -> Any:
    """IncrementalPipelineOptions of ``init=sfm`` (see the module docstring for every change)."""
    options = fixed_camera_options(settings.min_model_size, seed)
    options.min_num_matches = int(settings.min_num_matches)
    options.mapper.init_min_num_inliers = int(settings.init_min_num_inliers)
    options.mapper.abs_pose_min_num_inliers = int(settings.abs_pose_min_num_inliers)
    options.mapper.init_min_tri_angle = float(settings.init_min_tri_angle)
    options.triangulation.ignore_two_view_tracks = bool(settings.ignore_two_view_tracks)
    return options


def write_database(path: Path, K: np.ndarray, width: int, height: int,
                   features: list[InstanceFeatures], matches: dict[tuple[int, int], np.ndarray],
                   seed: int = 0) -> tuple[dict[tuple[int, int], np.ndarray], dict[str, int]]:
    """Fresh database with one camera, an image per instance, keypoints, matches and verified
    two-view geometries. Returns the verified inlier matches and {image name: instance}."""
    pycolmap = import_pycolmap()
    camera = colmap_camera(K, width, height)
    verified: dict[tuple[int, int], np.ndarray] = {}
    names = {}
    with pycolmap.Database.open(str(path)) as db:
        camera_id = db.write_camera(camera)
        image_ids = []
        for j, f in enumerate(features):
            image_id = db.write_image(pycolmap.Image(name=instance_name(j), camera_id=camera_id))
            image_ids.append(image_id)
            names[instance_name(j)] = j
            db.write_keypoints(image_id, (f.xy + COLMAP_OFFSET).astype(np.float32).reshape(-1, 2))
        options = pycolmap.TwoViewGeometryOptions()
        options.ransac.random_seed = int(seed)  # reproducible verification
        for (i, j), m in matches.items():
            m32 = np.ascontiguousarray(m, dtype=np.uint32)
            db.write_matches(image_ids[i], image_ids[j], m32)
            geometry = pycolmap.estimate_two_view_geometry(
                camera, features[i].xy + COLMAP_OFFSET, camera, features[j].xy + COLMAP_OFFSET, m32, options)
            db.write_two_view_geometry(image_ids[i], image_ids[j], geometry)
            inliers = np.asarray(geometry.inlier_matches, np.int64).reshape(-1, 2)
            if len(inliers):
                verified[(i, j)] = inliers
    return verified, names


class MapperSession:
    """A database written once (keypoints, matches, verified geometries) and mapped as often
    as needed: mapping runs with different seeds differ in their initial pair and in the
    order of registration, and under weak perspective some of them end distorted or mirrored
    (see :mod:`moomins.init.sfm.depth_flip`), so the caller may try several."""

    def __init__(self, K: np.ndarray, width: int, height: int, features: list[InstanceFeatures],
                 matches: dict[tuple[int, int], np.ndarray], seed: int = 0,
                 work_dir: Path | str | None = None) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="moomins_sfm_", dir=work_dir)
        self.root = Path(self._tmp.name)
        self.database = self.root / "database.db"
        self.verified, self.names = write_database(self.database, K, width, height, features, matches, seed)
        self.runs = 0

    def map(self, settings: MapperSettings, seed: int) -> list[SfMModel]:
        """Every model of one incremental mapping run (largest first)."""
        pycolmap = import_pycolmap()
        if not self.verified:
            return []
        out = self.root / f"sparse_{self.runs}"
        out.mkdir()
        self.runs += 1
        reconstructions = pycolmap.incremental_mapping(str(self.database), str(self.root), str(out),
                                                       mapper_options(settings, seed))
        models = [from_reconstruction(r, self.names, f"colmap model {k} (seed {seed})")
                  for k, r in sorted(reconstructions.items())]
        models.sort(key=lambda m: (-len(m.R), -m.num_points))
        return models

    def close(self) -> None:
        self._tmp.cleanup()

    def __enter__(self) -> "MapperSession":
        return self

    def __exit__(self, *args: object) -> None:
        self.close()
