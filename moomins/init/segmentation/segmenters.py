"""``segment()``: a scene → the same scene with instance masks, by the segmenter ``cfg.name``.

The built-in segmenters (``gt``, ``files``, ``classical``, ``sam3``; the package docstring
says what each does) are adapters from their module's masks to :func:`finish`, which makes the
masks disjoint (:func:`make_disjoint`), drops empty ones and puts them into the scene. Each
is registered in ``SEGMENTERS`` as ``f(scene, cfg) -> MultiInstanceScene`` and turns ``cfg``
into its options dataclass (:class:`GtOptions`, :class:`~.files.FilesOptions`,
:class:`~.classical.ClassicalOptions`, :class:`~.sam3.Sam3Options`: the schemas of the
``segmenter`` group); :func:`segment` also returns the segmenter's report.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from moomins.datamodules.readers.options import to_dict, to_schema
from moomins.errors import ConfigError, SceneError
from moomins.init.segmentation.classical import ClassicalOptions, segment_classical
from moomins.init.segmentation.files import FilesOptions, read_mask_source
from moomins.init.segmentation.sam3 import Sam3Options, run_sam3
from moomins.registry import SEGMENTERS
from moomins.scene import MultiInstanceScene


def make_disjoint(masks: np.ndarray, priority: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Give each pixel claimed by several masks to one of them.

    masks (J, H, W) bool; priority (J,) higher wins (None: the smaller mask wins, as an
    occluder's visible mask tends to be whole while the occluded one is the larger, looser
    guess). Returns the disjoint masks and the number of pixels reassigned.
    """
    J = len(masks)
    if J < 2:
        return masks, 0
    counts = masks.sum(axis=0)
    shared = counts > 1
    if not shared.any():
        return masks, 0
    if priority is None:
        priority = -masks.reshape(J, -1).sum(axis=1).astype(np.float64)
    order = np.argsort(-np.asarray(priority, dtype=np.float64), kind="stable")
    rank = np.empty(J, np.int64)
    rank[order] = np.arange(J)
    ys, xs = np.nonzero(shared)
    claims = masks[:, ys, xs]  # (J, P)
    ranks = np.where(claims, rank[:, None], J)
    winner = ranks.argmin(axis=0)
    out = masks.copy()
    out[:, ys, xs] = False
    out[winner, ys, xs] = True
    return out, int(shared.sum())


def finish(scene: MultiInstanceScene, visible: np.ndarray, amodal: np.ndarray | None,
           ids: np.ndarray, names: list[str] | None, report: dict[str, Any],
           priority: np.ndarray | None = None) -> tuple[MultiInstanceScene, dict[str, Any]]:
    """Disjoint, non-empty masks into the scene; the report completed."""
    visible = np.asarray(visible, dtype=bool)
    if visible.ndim != 3 or visible.shape[1:] != (scene.height, scene.width):
        raise SceneError(f"the segmenter returned masks of shape {visible.shape}; expected "
                         f"(J, {scene.height}, {scene.width})")
    visible, reassigned = make_disjoint(visible, priority)
    report["overlap_pixels_reassigned"] = reassigned
    keep = visible.reshape(len(visible), -1).any(axis=1)
    report["empty_dropped"] = int((~keep).sum())
    if not keep.any():
        raise SceneError(f"segmenter={report.get('name')} produced no instance mask for {scene.source}")
    visible = visible[keep]
    ids = np.asarray(ids, np.int64)[keep]
    names = [n for n, k in zip(names, keep) if k] if names is not None else None
    if amodal is not None:
        amodal = np.asarray(amodal, dtype=bool)[keep] | visible
    report["instances"] = int(len(visible))
    new = scene.with_masks(visible, amodal, ids, names)
    new.notes.append(f"segmenter={report.get('name')}: {len(visible)} instances"
                     + (f", {len(report['fragments'])} fragments rejected" if report.get("fragments") else "")
                     + (f", {reassigned} overlapping pixels reassigned" if reassigned else ""))
    return new, report


# ---------------------------------------------------------------------- the segmenters
@dataclass
class GtOptions:
    """``segmenter=gt``: the masks the scene reader loaded; no key but the name."""

    name: str = "gt"


def _gt(scene: MultiInstanceScene, cfg: Mapping[str, Any]) -> tuple[MultiInstanceScene, dict[str, Any]]:
    to_schema(cfg, GtOptions, "segmenter")  # refuses any other key
    if not scene.has_masks:
        raise ConfigError(f"segmenter=gt keeps the scene's masks, but {scene.source} has none; use "
                          "segmenter=classical, segmenter=files or segmenter=sam3")
    return scene, {"name": "gt", "instances": scene.J}


def _files(scene: MultiInstanceScene, cfg: Mapping[str, Any]) -> tuple[MultiInstanceScene, dict[str, Any]]:
    options = to_schema(cfg, FilesOptions, "segmenter")
    if not options.path:
        raise ConfigError("segmenter=files needs segmenter.path=FOLDER|labels.png|masks.json")
    visible, ids, names = read_mask_source(options.path, scene.height, scene.width, options.image_id)
    amodal = None
    if options.amodal:
        amodal, _, _ = read_mask_source(options.amodal, scene.height, scene.width, options.image_id)
        if len(amodal) != len(visible):
            raise SceneError(f"segmenter.amodal holds {len(amodal)} masks for {len(visible)} visible ones")
    return finish(scene, visible, amodal, ids, names, {"name": "files", "path": options.path})


def _classical(scene: MultiInstanceScene, cfg: Mapping[str, Any]) -> tuple[MultiInstanceScene, dict[str, Any]]:
    result = segment_classical(scene.image, ClassicalOptions.from_config(cfg))
    J = len(result.masks)
    return finish(scene, result.masks, None, np.arange(J), [f"classical {j}" for j in range(J)],
                  result.report)


def _sam3(scene: MultiInstanceScene, cfg: Mapping[str, Any]) -> tuple[MultiInstanceScene, dict[str, Any]]:
    options = to_schema(cfg, Sam3Options, "segmenter")
    masks, scores = run_sam3(scene.image, options)
    order = np.argsort(-scores, kind="stable")
    masks, scores = masks[order], scores[order]
    small = masks.reshape(len(masks), -1).sum(axis=1) < options.min_pixels
    report = {"name": "sam3", "prompt": options.prompt, "detections": int(len(masks)),
              "fragments": [{"area": int(m.sum())} for m in masks[small]]}
    masks, scores = masks[~small], scores[~small]
    return finish(scene, masks, None, np.arange(len(masks)), [f"sam3 {j}" for j in range(len(masks))],
                  report, priority=scores)


_IMPLEMENTATIONS = {"gt": _gt, "files": _files, "classical": _classical, "sam3": _sam3}


def segment(scene: MultiInstanceScene, cfg: Mapping[str, Any] | Any) -> tuple[MultiInstanceScene, dict[str, Any]]:
    """Run the segmenter ``cfg.name`` on ``scene``: (scene with masks, report)."""
    cfg = to_dict(cfg, "segmenter")
    name = cfg.get("name")
    if not name:
        raise ConfigError("segmenter.name is required (gt | files | classical | sam3 | a plug-in's name)")
    if name in _IMPLEMENTATIONS:
        return _IMPLEMENTATIONS[name](scene, cfg)
    segmenter = SEGMENTERS.get(name)  # a plug-in: its report is what it put into notes
    out = segmenter(scene, cfg)
    return out, {"name": name, "instances": out.J}


def _register(name: str) -> None:
    def segmenter(scene: MultiInstanceScene, cfg: Mapping[str, Any] | Any) -> MultiInstanceScene:
        return _IMPLEMENTATIONS[name](scene, cfg)[0]

    segmenter.__name__ = f"segment_{name}"
    segmenter.__doc__ = f"segmenter={name} (see moomins.init.segmentation)."
    SEGMENTERS.add(name, segmenter)


for _name in _IMPLEMENTATIONS:
    _register(_name)
