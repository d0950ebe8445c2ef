"""``init=sfm`` and ``init=sfm_plain``: object and poses from the masked instances alone.

The SfM "cameras" are the virtual cameras of the instances: the reconstruction's frame is the
object frame, and camera j's ``cam_from_world`` is T_c_o,j. Both initialisers return a pose for
EVERY instance of the scene (in mask order), a coloured point cloud in the object frame
(centred on the object: the midpoint of the cloud's 5-95 % extent) or a sphere when the cloud
is too sparse, in SfM units or, with a metric prior, in mm (:mod:`moomins.init.scale`).

``sfm`` (the default, the paper's step made robust):

1. keypoints of upsampled instance crops mapped back to the full frame (:mod:`.features`);
2. matches filtered by the colour layout around each keypoint before any geometry
   (:mod:`.matching`) — the remedy for symmetric confusion;
3. COLMAP's verification and incremental mapping with the options of :mod:`.colmap`, every
   model kept; up to ``mapper_runs`` runs with successive seeds, the first whose largest
   model passes the visibility test kept (:func:`_best_mapping`);
4. each model's depth flip resolved by the visibility of its points (:mod:`.flip`);
5. the largest model grown by registering every other instance by 2D-3D matching and PnP,
   the other models merged through the instances they share with it, bundle adjustment
   after each round (:mod:`.pnp`, :mod:`.merge`); the flip is checked again on the result;
6. instances still unregistered get a best guess (:mod:`.guess`) and are flagged; the
   refinement's robust instance removal handles outliers.

``sfm_plain``: COLMAP's own pipeline on the J masked full images (:mod:`.plain`), largest
model, no flip handling; the baseline.

The report (``Initialisation.report``) has per stage the instances registered, the models
found, the flip decisions, timings and, when the scene has ground-truth poses, the rotation
errors of the initial poses after Sim(3) alignment (:mod:`.report`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import fields
from typing import Any, Mapping

import numpy as np

from moomins.errors import ConfigError
from moomins.init.base import Initialisation
from moomins.init.colmap import MapperSession, MapperSettings
from moomins.init.features import SiftOptions, extract_features
from moomins.init.flip import observed_front_fraction, resolve_model_flip, robust_centre, thickness
from moomins.init.guess import guess_poses, mask_geometry, recentre
from moomins.init.matching import MatchOptions, match_all
from moomins.init.merge import merge_into
from moomins.init.model import SfMModel, bundle_adjust, project
from moomins.init.pnp import PnPOptions, filter_model, grow
from moomins.init.report import evaluate_against_gt
from moomins.init.scale import metric_scale
from moomins.registry import INITIALISERS
from moomins.scene import MultiInstanceScene

log = logging.getLogger(__name__)


def _section(cfg: Mapping[str, Any], key: str) -> dict[str, Any]:
    value = cfg.get(key) if cfg is not None else None
    if value is None:
        return {}
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(value):
            return dict(OmegaConf.to_container(value, resolve=True))  # type: ignore[arg-type]
    except ImportError:
        pass
    return dict(value)


def _options(cls: type, values: Mapping[str, Any], where: str) -> Any:
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"unknown option init.{where}.{unknown[0]}; known: {', '.join(sorted(known))}")
    return cls(**values)


def _check_scene(scene: MultiInstanceScene, name: str) -> None:
    if not scene.has_masks or scene.J == 0:
        raise ConfigError(f"init={name} needs instance masks and {scene.source} has none: choose "
                          "segmenter=classical, segmenter=files or segmenter=sam3")
    if scene.J < 3:
        raise ConfigError(f"init={name} needs at least 3 instances to reconstruct the object, the "
                          f"scene has {scene.J}; use init=gt_noise")


def point_colours(model: SfMModel, image: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P, C) mean image colour at every point's projections into its observing instances."""
    H, W, C = image.shape
    total = np.zeros((model.num_points, C))
    count = np.zeros(model.num_points)
    for j in np.unique(model.obs_instance):
        sel = model.obs_instance == j
        p = model.obs_point[sel]
        uv, z = project(K, model.R[j], model.t[j], model.points[p])
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
        ok = z > 0
        np.add.at(total, p[ok], image[v[ok], u[ok]])
        np.add.at(count, p[ok], 1)
    return (total / np.maximum(count, 1)[:, None]).clip(0, 1)


def _finish(scene: MultiInstanceScene, model: SfMModel | None, features: list | None,
            matches: dict, cfg: Mapping[str, Any], report: dict[str, Any], name: str) -> Initialisation:
    """Recentre, guess the missing instances, scale, choose the geometry, fill the report."""
    J = scene.J
    started = time.time()
    if model is not None and len(model.R):
        centre = robust_centre(model.points) if model.num_points else np.zeros(3)
        t_reg, points = recentre(model.R, model.t, model.points, centre)
        R_reg = dict(model.R)
        colours = point_colours(model, scene.image, scene.K) if model.num_points else None
        flags = dict(model.flags)
    else:
        R_reg, t_reg, points, colours, flags = {}, {}, np.zeros((0, 3)), None, {}
    missing = [j for j in range(J) if j not in R_reg]
    guesses = guess_poses(missing, R_reg, t_reg, scene.K, scene.visible_masks, features or [],
                          matches if features is not None else {})
    R = np.zeros((J, 3, 3))
    t = np.zeros((J, 3))
    status = []
    for j in range(J):
        if j in R_reg:
            R[j], t[j] = R_reg[j], t_reg[j]
            status.append(flags.get(j, "colmap"))
        else:
            R[j], t[j], how = guesses[j]
            status.append(f"guess ({how})")

    factor, scale_report = metric_scale(_section(cfg, "metric_scale"),
                                        np.array([R_reg[j] for j in sorted(R_reg)]).reshape(-1, 3, 3),
                                        np.array([t_reg[j] for j in sorted(t_reg)]).reshape(-1, 3),
                                        points, np.zeros(3))
    t = t * factor
    points = points * factor
    units = scale_report["units"]

    min_points = int(cfg.get("min_points", 50))
    _, areas = mask_geometry(scene.visible_masks)
    if len(points) >= min_points:
        geometry = {"geometry": "points", "points": points, "colours": colours}
    else:
        # Sphere of the object's apparent size at the median depth.
        radius = float(np.median(np.sqrt(areas / np.pi) * t[:, 2] / scene.K[0, 0]))
        geometry = {"geometry": "sphere", "radius": radius, "center": np.zeros(3)}

    report.update({
        "name": name, "instances": J, "registered": len(R_reg),
        "status": [{"mask_id": int(scene.instance_ids[j]), "how": status[j]} for j in range(J)],
        "flagged": [int(scene.instance_ids[j]) for j in range(J) if status[j].startswith("guess")],
        "points": int(len(points)), "geometry": geometry["geometry"], "scale": scale_report,
    })
    report.setdefault("timings_s", {})["finish"] = round(time.time() - started, 3)
    if scene.gt_R is not None:
        report["gt"] = evaluate_against_gt(R, t, scene, registered=[j in R_reg for j in range(J)])
    return Initialisation(R=R, t=t, units=units, report=report, **geometry)


def _best_mapping(session: MapperSession, settings: MapperSettings, seed: int, J: int, runs: int,
                  stop_quality: float) -> tuple[list[SfMModel], list[dict[str, Any]]]:
    """The models of the best of up to ``runs`` mapping runs (seeds seed, seed + 1, ...).

    Under weak perspective a run may end mirrored or, worse, distorted with some instances
    flipped against the others, while registering everything (measured on one 40-die scene:
    3 of 6 seeds). The visibility of the largest model tells them apart without ground truth:
    its front fraction (:func:`moomins.init.flip.observed_front_fraction`) is ~1 for a
    correct model, ~0 for a mirrored one (fixed by the flip step) and in between for a
    distorted one. Quality = max(front, 1 - front), weighted down for models smaller than half
    the instances; the runs stop at the first of quality >= ``stop_quality`` and that size. (For
    a flat cloud the quality is noise and the flip step decides by reprojection instead.)"""
    best, best_score, log = [], -1.0, []
    for k in range(max(runs, 1)):
        models = session.map(settings, seed + k)
        if not models:
            log.append({"seed": seed + k, "instances": 0})
            continue
        front = observed_front_fraction(models[0])
        quality = max(front, 1.0 - front)
        size = len(models[0].R)
        score = quality * min(1.0, size / (0.5 * J))
        log.append({"seed": seed + k, "instances": size, "models": len(models), "front": round(front, 3),
                    "thickness": round(thickness(models[0]), 3)})
        if score > best_score:
            best, best_score = models, score
        if quality >= stop_quality and size >= 0.5 * J:
            break
    return best, log


def _timed(report: dict[str, Any], key: str, started: float) -> None:
    report.setdefault("timings_s", {})[key] = round(time.time() - started, 3)


@INITIALISERS.register("sfm")
def sfm_initialisation(scene: MultiInstanceScene, cfg: Mapping[str, Any], seed: int = 0) -> Initialisation:
    """The robust zero-shot initialisation (module docstring)."""
    _check_scene(scene, "sfm")
    cfg = cfg if cfg is not None else {}
    sift = _options(SiftOptions, _section(cfg, "features"), "features")
    match_options = _options(MatchOptions, _section(cfg, "matching"), "matching")
    settings = _options(MapperSettings, _section(cfg, "mapper"), "mapper")
    pnp_options = _options(PnPOptions, _section(cfg, "pnp"), "pnp")
    flip_cfg = _section(cfg, "flip")
    report: dict[str, Any] = {"stages": {}}
    H, W, K = scene.height, scene.width, scene.K

    started = time.time()
    features = extract_features(scene.image, scene.visible_masks, sift)
    _timed(report, "features", started)
    report["keypoints_per_instance"] = float(np.mean([len(f) for f in features]))

    started = time.time()
    matches = match_all(features, match_options)
    _timed(report, "matching", started)
    report["matched_pairs"] = len(matches)

    started = time.time()
    with MapperSession(K, W, H, features, matches, seed, cfg.get("work_dir")) as session:
        verified = session.verified
        models, report["mapper_runs"] = _best_mapping(session, settings, seed, scene.J,
                                                      int(cfg.get("mapper_runs", 6)),
                                                      float(cfg.get("stop_quality", 0.95)))
    _timed(report, "mapping", started)
    report["verified_pairs"] = len(verified)
    report["models"] = [{"source": m.source, "instances": len(m.R), "points": m.num_points} for m in models]
    report["stages"]["colmap"] = len(models[0].R) if models else 0

    if not models:
        log.warning("init=sfm: COLMAP found no model; every pose is a guess")
        return _finish(scene, None, features, verified, cfg, report, "sfm")

    started = time.time()
    margin = float(flip_cfg.get("margin", 0.1))
    resolved, decisions = [], []
    for m in models:
        m2, decision = resolve_model_flip(m, K, W, H, features, margin=margin)
        resolved.append(m2)
        decisions.append({"source": m.source, **decision.as_dict()})
    report["flips"] = {"models": decisions, "models_mirrored": int(sum(d["mirrored"] for d in decisions))}
    _timed(report, "flip", started)

    started = time.time()
    reference = resolved[0]
    reference, pnp_log = grow(reference, features, K, W, H, pnp_options, seed=seed)
    report["stages"]["pnp"] = len(reference.R)
    merges = []
    if bool(cfg.get("merge", True)):
        for other in resolved[1:]:
            if set(other.R) <= set(reference.R):
                continue
            merged = merge_into(reference, other)
            if merged is None:
                continue
            reference, info = merged
            merges.append({k: v for k, v in info.items() if k != "added"} | {"added": len(info["added"])})
            reference = filter_model(bundle_adjust(reference, K, W, H, features), K, features,
                                     pnp_options.filter_error)
        if merges:
            reference, more = grow(reference, features, K, W, H, pnp_options, seed=seed)
            pnp_log.update(more)
    report["merges"] = merges
    report["stages"]["merged"] = len(reference.R)
    report["pnp"] = {"registered": len(pnp_log),
                     "instance_flips": int(sum(v["flipped"] for v in pnp_log.values()))}
    _timed(report, "register", started)

    # The grown model's flip again: registration and merging may have changed its support.
    started = time.time()
    final, decision = resolve_model_flip(reference, K, W, H, features, margin=margin)
    report["flips"]["final"] = decision.as_dict()
    final = filter_model(bundle_adjust(final, K, W, H, features), K, features, pnp_options.filter_error)
    report["front_fraction"] = observed_front_fraction(final)
    _timed(report, "final_ba", started)
    report["stages"]["final"] = len(final.R)
    return _finish(scene, final, features, verified, cfg, report, "sfm")


@INITIALISERS.register("sfm_plain")
def sfm_plain_initialisation(scene: MultiInstanceScene, cfg: Mapping[str, Any], seed: int = 0) -> Initialisation:
    """The paper's plain COLMAP variant (see :mod:`moomins.init.plain`)."""
    from moomins.init.plain import run_plain

    _check_scene(scene, "sfm_plain")
    cfg = cfg if cfg is not None else {}
    report: dict[str, Any] = {"stages": {}}
    started = time.time()
    plain_cfg = {"sift": _section(cfg, "sift"), "mapper": _section(cfg, "mapper"),
                 "min_model_size": cfg.get("min_model_size", 10)}
    models, stats = run_plain(scene.image, scene.K, scene.visible_masks, plain_cfg, seed, cfg.get("work_dir"))
    _timed(report, "colmap", started)
    report.update(stats)
    report["models"] = [{"source": m.source, "instances": len(m.R), "points": m.num_points} for m in models]
    report["stages"]["colmap"] = len(models[0].R) if models else 0
    return _finish(scene, models[0] if models else None, None, {}, cfg, report, "sfm_plain")
