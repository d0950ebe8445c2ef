"""``init=sfm`` (the default): the paper's SfM step made robust, in six steps (and a planar path).

1. keypoints of upsampled instance crops mapped back to the full frame (:mod:`.features`);
2. matches filtered by the colour layout around each keypoint before any geometry
   (:mod:`.matching`) — the remedy for symmetric confusion;
3. COLMAP's verification and incremental mapping with the options of :mod:`.colmap`, every
   model kept; up to ``mapper_runs`` runs with successive seeds, the first whose largest
   model passes the visibility test kept (:func:`_best_mapping`);
4. each model's depth flip resolved by the visibility of its points (:mod:`.depth_flip`);
5. the largest model grown by registering every other instance by 2D-3D matching and PnP,
   the other models merged through the instances they share with it, bundle adjustment
   after each round (:mod:`.pnp`, :mod:`.merge`); the flip is checked again on the result;
6. instances still unregistered get a best guess (:mod:`.unregistered`) and are flagged
   (:mod:`.finish`); the refinement's robust instance removal handles outliers.

The planar path (:mod:`.planar`, ``init.planar``) runs between steps 4 and 5: for objects
that rest on a large face every match is a plane, COLMAP's models of such groups are flat
and wrong (the planar-pose ambiguity in every instance), and the homography path poses them
instead. Its models compete with COLMAP's: flat COLMAP models (thinner than
``planar.max_thickness``) are dropped when the planar path found a model; the largest
planar model is the reference when it has at least ``planar.min_share`` of the largest
COLMAP model's instances (a face group of packs is the group COLMAP maps, wrongly), the
largest model of all otherwise. A planar reference is the
result as it is (steps 5 and the final flip test are skipped: their bundle adjustments
with free points undo the plane's evidence); the instances it leaves out get step 6's guesses.

The report (``Initialisation.report``) has per stage the instances registered, the models
found, the flip decisions, timings and, when the scene has ground-truth poses, the rotation
errors of the initial poses after Sim(3) alignment (:mod:`.report`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from moomins.datamodules.readers.options import to_schema
from moomins.init.base import Initialisation
from moomins.init.sfm.colmap import MapperSession, MapperSettings
from moomins.init.sfm.config import SfmBaseOptions, check_scene
from moomins.init.sfm.depth_flip import FlipOptions, observed_front_fraction, resolve_model_flip, thickness
from moomins.init.sfm.features import InstanceFeatures, SiftOptions, extract_features
from moomins.init.sfm.finish import finish_initialisation
from moomins.init.sfm.matching import MatchOptions, match_all
from moomins.init.sfm.merge import merge_into
from moomins.init.sfm.planar import PlanarOptions, planar_models
from moomins.init.sfm.pnp import PnPOptions, filter_model, grow
from moomins.init.sfm.reconstruction import SfMModel, bundle_adjust
from moomins.init.sfm.report import record_time
from moomins.registry import INITIALISERS
from moomins.scene import MultiInstanceScene

log = logging.getLogger(__name__)

Matches = dict[tuple[int, int], np.ndarray]


@dataclass
class SfmOptions(SfmBaseOptions):
    """``init=sfm``: a section per step (the classes' comments document their keys)."""

    name: str = "sfm"
    features: SiftOptions = field(default_factory=SiftOptions)
    matching: MatchOptions = field(default_factory=MatchOptions)
    mapper: MapperSettings = field(default_factory=MapperSettings)
    mapper_runs: int = 6  # mapping runs (seeds seed, seed+1, ...) until one passes ...
    stop_quality: float = 0.95  # ... the visibility test: max(front, 1 - front) of its largest model
    flip: FlipOptions = field(default_factory=FlipOptions)
    pnp: PnPOptions = field(default_factory=PnPOptions)
    merge: bool = True  # merge the other COLMAP models through shared instances
    planar: PlanarOptions = field(default_factory=PlanarOptions)


def _features_and_matches(scene: MultiInstanceScene, sift: SiftOptions, match_options: MatchOptions,
                          report: dict[str, Any]) -> tuple[list[InstanceFeatures], Matches]:
    """Steps 1-2: every instance's keypoints and the appearance-gated matches of every pair."""
    started = time.time()
    features = extract_features(scene.image, scene.visible_masks, sift)
    record_time(report, "features", started)
    report["keypoints_per_instance"] = float(np.mean([len(f) for f in features]))

    started = time.time()
    matches = match_all(features, match_options)
    record_time(report, "matching", started)
    report["matched_pairs"] = len(matches)
    return features, matches


def _best_mapping(session: MapperSession, settings: MapperSettings, seed: int, J: int, runs: int,
                  stop_quality: float) -> tuple[list[SfMModel], list[dict[str, Any]]]:
    """The models of the best of up to ``runs`` mapping runs (seeds seed, seed + 1, ...).

    Under weak perspective a run may end mirrored or, worse, distorted with some instances
    flipped against the others, while registering everything (measured on one 40-die scene:
    3 of 6 seeds). The visibility of the largest model tells them apart without ground truth:
    its front fraction (:func:`moomins.init.sfm.depth_flip.observed_front_fraction`) is ~1 for a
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


def _map(scene: MultiInstanceScene, features: list[InstanceFeatures], matches: Matches,
         options: SfmOptions, seed: int, report: dict[str, Any]) -> tuple[list[SfMModel], Matches]:
    """Step 3: the models of the best mapping run (largest first) and the verified matches."""
    started = time.time()
    with MapperSession(scene.K, scene.width, scene.height, features, matches, seed,
                       options.work_dir) as session:
        verified = session.verified
        models, report["mapper_runs"] = _best_mapping(session, options.mapper, seed, scene.J,
                                                      options.mapper_runs, options.stop_quality)
    record_time(report, "mapping", started)
    report["verified_pairs"] = len(verified)
    report["models"] = [{"source": m.source, "instances": len(m.R), "points": m.num_points} for m in models]
    report["stages"]["colmap"] = len(models[0].R) if models else 0
    return models, verified


def _resolve_flips(models: list[SfMModel], K: np.ndarray, W: int, H: int, features: list[InstanceFeatures],
                   margin: float, report: dict[str, Any]) -> list[SfMModel]:
    """Step 4: every model or its mirror, whichever the evidence favours."""
    started = time.time()
    resolved, decisions = [], []
    for m in models:
        m2, decision = resolve_model_flip(m, K, W, H, features, margin=margin)
        resolved.append(m2)
        decisions.append({"source": m.source, **decision.as_dict()})
    report["flips"] = {"models": decisions, "models_mirrored": int(sum(d["mirrored"] for d in decisions))}
    record_time(report, "flip", started)
    return resolved


def _with_planar(models: list[SfMModel], scene: MultiInstanceScene, features: list[InstanceFeatures],
                 matches: Matches, options: PlanarOptions, report: dict[str, Any]) -> list[SfMModel]:
    """The planar path's models among COLMAP's (module docstring): largest first."""
    started = time.time()
    planar, report["planar"] = planar_models(features, matches, scene.K, scene.visible_masks, options)
    record_time(report, "planar", started)
    flat = [m for m in models if thickness(m) < options.max_thickness] if planar else []
    report["planar"]["colmap_flat_dropped"] = len(flat)
    kept = [m for m in models if not any(m is f for f in flat)]
    largest = max((len(m.R) for m in kept), default=0)
    if planar and len(planar[0].R) >= options.min_share * largest:
        return planar + kept
    return sorted(kept + planar, key=lambda m: -len(m.R))


def _planar_reference(reference: SfMModel, report: dict[str, Any]) -> SfMModel:
    """A planar group as the result, as it is: PnP growth, merging and the final flip test
    all bundle-adjust with free points, which undoes the plane's evidence (on a generated
    8-box scene, a group of 6 at 3-10 degrees ended at 112 degrees after PnP added 2)."""
    for stage in ("pnp", "merged", "final"):
        report["stages"][stage] = len(reference.R)
    report["pnp"] = {"registered": 0, "instance_flips": 0}
    report["merges"] = []
    report["flips"]["final"] = "skipped: planar reference"
    report["front_fraction"] = observed_front_fraction(reference)
    return reference


def _merge_others(reference: SfMModel, others: list[SfMModel], K: np.ndarray, W: int, H: int,
                  features: list[InstanceFeatures], filter_error: float) -> tuple[SfMModel, list[dict]]:
    """The other models merged into ``reference`` through the instances they share, each
    merge bundle-adjusted; and what each merge did."""
    merges = []
    for other in others:
        if set(other.R) <= set(reference.R):
            continue
        merged = merge_into(reference, other)
        if merged is None:
            continue
        reference, info = merged
        merges.append({k: v for k, v in info.items() if k != "added"} | {"added": len(info["added"])})
        reference = filter_model(bundle_adjust(reference, K, W, H, features), K, features, filter_error)
    return reference, merges


def _register_and_merge(resolved: list[SfMModel], features: list[InstanceFeatures], K: np.ndarray,
                        W: int, H: int, pnp_options: PnPOptions, merge: bool, seed: int,
                        report: dict[str, Any]) -> SfMModel:
    """Step 5 up to the final check: the largest model grown by PnP, the others merged into it
    (and the result grown again)."""
    started = time.time()
    reference, pnp_log = grow(resolved[0], features, K, W, H, pnp_options, seed=seed)
    report["stages"]["pnp"] = len(reference.R)
    merges = []
    if merge:
        reference, merges = _merge_others(reference, resolved[1:], K, W, H, features,
                                          pnp_options.filter_error)
        if merges:
            reference, more = grow(reference, features, K, W, H, pnp_options, seed=seed)
            pnp_log.update(more)
    report["merges"] = merges
    report["stages"]["merged"] = len(reference.R)
    report["pnp"] = {"registered": len(pnp_log),
                     "instance_flips": int(sum(v["flipped"] for v in pnp_log.values()))}
    record_time(report, "register", started)
    return reference


def _final_flip(reference: SfMModel, features: list[InstanceFeatures], K: np.ndarray, W: int, H: int,
                margin: float, filter_error: float, report: dict[str, Any]) -> SfMModel:
    """The grown model's flip again (registration and merging may have changed its support),
    then a last bundle adjustment."""
    started = time.time()
    final, decision = resolve_model_flip(reference, K, W, H, features, margin=margin)
    report["flips"]["final"] = decision.as_dict()
    final = filter_model(bundle_adjust(final, K, W, H, features), K, features, filter_error)
    report["front_fraction"] = observed_front_fraction(final)
    record_time(report, "final_ba", started)
    report["stages"]["final"] = len(final.R)
    return final


@INITIALISERS.register("sfm")
def sfm_initialisation(scene: MultiInstanceScene, cfg: Mapping[str, Any] | None,
                       seed: int = 0) -> Initialisation:
    """The robust zero-shot initialisation (module docstring); ``cfg``: the keys of :class:`SfmOptions`."""
    options = to_schema(cfg, SfmOptions, "init")
    check_scene(scene, "sfm")
    margin, pnp_options = options.flip.margin, options.pnp
    report: dict[str, Any] = {"stages": {}}
    H, W, K = scene.height, scene.width, scene.K

    features, matches = _features_and_matches(scene, options.features, options.matching, report)
    models, verified = _map(scene, features, matches, options, seed, report)
    resolved = _resolve_flips(models, K, W, H, features, margin, report)
    if options.planar.enabled:
        resolved = _with_planar(resolved, scene, features, matches, options.planar, report)
    if not resolved:
        log.warning("init=sfm: no model (COLMAP%s); every pose is a guess",
                    ", planar path" if options.planar.enabled else "")
        return finish_initialisation(scene, None, features, verified, options, report)
    if resolved[0].source.startswith("planar"):
        return finish_initialisation(scene, _planar_reference(resolved[0], report), features, verified,
                                     options, report)
    reference = _register_and_merge(resolved, features, K, W, H, pnp_options, options.merge, seed, report)
    final = _final_flip(reference, features, K, W, H, margin, pnp_options.filter_error, report)
    return finish_initialisation(scene, final, features, verified, options, report)
