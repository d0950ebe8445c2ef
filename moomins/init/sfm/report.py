"""The initialisation's report: the timings of its stages, and with ground truth how good the
initial poses are.

Rotation errors are per instance after the Sim(3) alignment of the evaluation
(:func:`moomins.eval.poses.pose_errors`, evo's APE), once over all instances (what the run's
``metrics.json`` reports as ``init``) and once aligned on the registered instances only (so that
guessed outliers do not pull the alignment). Thresholds: 5 degrees, and 15 degrees, the
refinement's convergence radius in the paper (Sec. 5.4).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from moomins.eval.poses import pose_errors
from moomins.scene import MultiInstanceScene


def record_time(report: dict[str, Any], stage: str, started: float) -> None:
    """``report["timings_s"][stage]``: seconds since ``started`` (``time.time()``), to the ms."""
    report.setdefault("timings_s", {})[stage] = round(time.time() - started, 3)


def summarise(rot_deg: np.ndarray) -> dict[str, Any]:
    """Mean, median and the fractions within 5 and 15 degrees."""
    if len(rot_deg) == 0:
        return {"mre_deg": None, "median_deg": None, "within_5": None, "within_15": None}
    return {"mre_deg": float(np.mean(rot_deg)), "median_deg": float(np.median(rot_deg)),
            "within_5": float(np.mean(rot_deg < 5.0)), "within_15": float(np.mean(rot_deg < 15.0))}


def evaluate_against_gt(R: np.ndarray, t: np.ndarray, scene: MultiInstanceScene,
                        registered: list[bool]) -> dict[str, Any]:
    """Rotation errors of the poses (J,3,3), (J,3) against the scene's GT (same order)."""
    out: dict[str, Any] = {}
    try:
        errors = pose_errors(R, t, scene.gt_R, scene.gt_t, align="sim3")
        out["all"] = summarise(errors.rot_deg) | {"mte": float(errors.mte)}
        out["rot_deg"] = [round(float(v), 2) for v in errors.rot_deg]
    except Exception as error:  # degenerate alignment (collinear centres): report, do not fail
        out["all"] = summarise(np.zeros(0)) | {"error": str(error)}
    index = np.flatnonzero(registered)
    if len(index) >= 3:
        try:
            errors = pose_errors(R[index], t[index], scene.gt_R[index], scene.gt_t[index], align="sim3")
            out["registered"] = summarise(errors.rot_deg) | {"count": int(len(index))}
        except Exception as error:
            out["registered"] = {"count": int(len(index)), "error": str(error)}
    else:
        out["registered"] = {"count": int(len(index))}
    return out
