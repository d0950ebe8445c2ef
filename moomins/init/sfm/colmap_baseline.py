"""``init=sfm_plain``: the paper's SfM step as COLMAP runs it, the baseline.

J masked full images (the instance's pixels, black elsewhere) of one shared PINHOLE camera
with the photo's K; COLMAP's SIFT, exhaustive matching with its geometric verification, and
incremental mapping. Options changed from COLMAP's defaults (the config keys:
:class:`SfmPlainOptions`):

- the camera is PINHOLE with fixed, known intrinsics (the photo is calibrated): focal length,
  principal point and extra parameters are not refined (``ba_refine_*`` and
  ``abs_pose_refine_*`` False);
- a single camera for all images (``camera_mode=SINGLE``);
- one thread and the run's seed, for reproducible runs.

Everything else (SIFT peak threshold, ratio 0.8, cross check, ``min_model_size=10``,
``init_min_num_inliers=100``, ...) is COLMAP's default; ``mapper.*`` keys override mapper
options for the "relaxed" variants. The largest model is the result; instances it does not
register get the fallback guess of :mod:`moomins.init.sfm.unregistered` (flagged in the report),
as in ``init=sfm`` (:mod:`.finish`); there is no flip handling.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from moomins.datamodules.readers.options import to_schema
from moomins.init.base import Initialisation
from moomins.init.colour import to_rgb8
from moomins.init.sfm.colmap import fixed_camera_options, import_pycolmap
from moomins.init.sfm.config import SfmBaseOptions, check_scene
from moomins.init.sfm.finish import finish_initialisation
from moomins.init.sfm.reconstruction import COLMAP_OFFSET, SfMModel, from_reconstruction, instance_name
from moomins.init.sfm.report import record_time
from moomins.registry import INITIALISERS
from moomins.scene import MultiInstanceScene


@dataclass
class SfmPlainOptions(SfmBaseOptions):
    """``init=sfm_plain``: COLMAP's options, overridden where given."""

    name: str = "sfm_plain"
    sift: dict[str, Any] = field(default_factory=dict)  # SiftExtractionOptions, e.g. {peak_threshold: 0.002}
    # IncrementalMapper / Triangulator / Pipeline options, e.g. the relaxed variant
    # {init_min_num_inliers: 50, abs_pose_min_num_inliers: 15, ignore_two_view_tracks: false}
    mapper: dict[str, Any] = field(default_factory=dict)
    min_model_size: int = 10  # COLMAP's default


def masked_images(image: np.ndarray, masks: np.ndarray, folder: Path) -> list[str]:
    """Write one PNG per instance (black outside its mask); returns the file names."""
    names = []
    eight = to_rgb8(image)
    for j, mask in enumerate(masks):
        name = instance_name(j) + ".png"
        out = np.where(mask[..., None], eight, 0).astype(np.uint8)
        cv2.imwrite(str(folder / name), cv2.cvtColor(out, cv2.COLOR_RGB2BGR))
        names.append(name)
    return names


def run_plain(image: np.ndarray, K: np.ndarray, masks: np.ndarray, options: SfmPlainOptions,
              seed: int) -> tuple[list[SfMModel], dict[str, Any]]:
    """COLMAP's own pipeline on the masked images: every model (largest first) and counts."""
    pycolmap = import_pycolmap()
    with tempfile.TemporaryDirectory(prefix="moomins_sfm_plain_", dir=options.work_dir) as tmp:
        root = Path(tmp)
        images = root / "images"
        images.mkdir()
        names = masked_images(image, masks, images)
        database = root / "database.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(f"{v:.10g}" for v in
                                        (K[0, 0], K[1, 1], K[0, 2] + COLMAP_OFFSET, K[1, 2] + COLMAP_OFFSET))
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = 1
        for key, value in options.sift.items():
            setattr(extraction.sift, key, value)
        pycolmap.extract_features(str(database), str(images), image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = 1
        pycolmap.match_exhaustive(str(database), matching_options=matching, device=pycolmap.Device.cpu)
        with pycolmap.Database.open(str(database)) as db:
            keypoints = int(db.num_keypoints())
            verified_pairs = int(db.num_verified_image_pairs())
            inlier_matches = int(db.num_inlier_matches())
        (root / "sparse").mkdir()
        mapping = fixed_camera_options(options.min_model_size, seed)
        for key, value in options.mapper.items():
            target = mapping.mapper if hasattr(mapping.mapper, key) else (
                mapping.triangulation if hasattr(mapping.triangulation, key) else mapping)
            setattr(target, key, value)
        reconstructions = pycolmap.incremental_mapping(str(database), str(images), str(root / "sparse"),
                                                       mapping)
        lookup = {name: j for j, name in enumerate(names)}
        models = [from_reconstruction(r, lookup, f"colmap model {k}") for k, r in sorted(reconstructions.items())]
    models.sort(key=lambda m: (-len(m.R), -m.num_points))
    stats = {"keypoints": keypoints, "verified_pairs": verified_pairs, "inlier_matches": inlier_matches,
             "keypoints_per_instance": keypoints / max(len(masks), 1)}
    return models, stats


@INITIALISERS.register("sfm_plain")
def sfm_plain_initialisation(scene: MultiInstanceScene, cfg: Mapping[str, Any] | None,
                             seed: int = 0) -> Initialisation:
    """The paper's plain COLMAP variant (module docstring); ``cfg``: the keys of :class:`SfmPlainOptions`."""
    options = to_schema(cfg, SfmPlainOptions, "init")
    check_scene(scene, "sfm_plain")
    report: dict[str, Any] = {"stages": {}}
    started = time.time()
    models, stats = run_plain(scene.image, scene.K, scene.visible_masks, options, seed)
    record_time(report, "colmap", started)
    report.update(stats)
    report["models"] = [{"source": m.source, "instances": len(m.R), "points": m.num_points} for m in models]
    report["stages"]["colmap"] = len(models[0].R) if models else 0
    return finish_initialisation(scene, models[0] if models else None, None, {}, options, report)
