"""Rows of the report: runs that differ only by their seed become one row (mean ± std, n), and each
row is labelled by the overrides that set it apart from the other rows of its table.

A run's overrides are its ``.hydra/overrides.yaml`` (what was typed on the command line). The
``seed=`` override is the aggregation axis, never part of a label. A run that did not finish is
a row of its own (with its status), so that it is seen, never averaged in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from moomins.report.collect import Run

# (column, stage of metrics.json, key): Table 2's columns, in its order
METRICS = (("init MRE", "init", "mre_deg"), ("init MTE", "init", "mte"), ("init d_c", "init", "chamfer"),
           ("MRE", "final", "mre_deg"), ("MTE", "final", "mte"), ("d_c", "final", "chamfer"))
# Table 2's columns and, after them, the final MRE with the object's symmetries (evo's for an object
# without) and the object positions' error in the camera frame (null in runs made before they existed)
RESULTS = METRICS + (("MRE sym", "final", "mre_sym_deg"), ("MTE obj", "final", "mte_obj"))


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation (ddof = 1; None for n < 2) of the n finite values."""

    mean: Optional[float]
    std: Optional[float]
    n: int

    @staticmethod
    def of(values: list[Optional[float]]) -> "Stat":
        finite = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
        if not len(finite):
            return Stat(None, None, 0)
        return Stat(float(finite.mean()), float(finite.std(ddof=1)) if len(finite) > 1 else None, len(finite))


def override_key(override: str) -> str:
    """``+ablation=none`` → ``ablation``; ``init.rot_deg=5`` → ``init.rot_deg``."""
    return override.split("=", 1)[0].lstrip("+~")


def override_value(overrides: list[str], key: str) -> Optional[str]:
    """The value a run's overrides give ``key`` (with or without ``+``), or None."""
    for override in overrides:
        if override_key(override) == key and "=" in override:
            return override.split("=", 1)[1]
    return None


@dataclass
class Group:
    """One row: the runs that share their overrides but the seed (or one run that did not finish)."""

    overrides: list[str]  # without seed=
    tag: Optional[str]
    runs: list[Run] = field(default_factory=list)

    @property
    def status(self) -> str:
        return self.runs[0].status

    @property
    def message(self) -> str:
        return self.runs[0].message

    @property
    def seeds(self) -> list[str]:
        return [override_value(run.overrides, "seed") or str(run.config.get("seed", "?")) for run in self.runs]

    @property
    def units(self) -> str:
        """The units of MTE and d_c: the ground truth's (metrics.json's error_units)."""
        finished = [run.metrics for run in self.runs if run.metrics]
        return str(finished[0].get("error_units", finished[0].get("units", "unknown"))) if finished else "unknown"

    def values(self, stage: str, key: str) -> list[Optional[float]]:
        return [((run.metrics or {}).get(stage) or {}).get(key) for run in self.runs]

    def stat(self, stage: str, key: str) -> Stat:
        return Stat.of(self.values(stage, key))

    def top_level(self, key: str) -> Stat:
        """A top-level number of metrics.json (steps, seconds)."""
        return Stat.of([(run.metrics or {}).get(key) for run in self.runs])

    def instances(self) -> list[dict[str, Any]]:
        """The per-instance records of every run of the row, pooled."""
        return [record for run in self.runs for record in (run.metrics or {}).get("instances") or []
                if isinstance(record, dict)]


def group_runs(runs: list[Run]) -> list[Group]:
    """Finished runs grouped by their overrides other than the seed, in the order first seen; each
    other run a group of its own."""
    groups: dict[Any, Group] = {}
    for run in runs:
        overrides = [o for o in run.overrides if override_key(o) != "seed"]
        key = (tuple(sorted(overrides)), run.tag) if run.finished else run.path
        groups.setdefault(key, Group(overrides, run.tag)).runs.append(run)
    return list(groups.values())


def distinct_parts(override_lists: list[list[str]]) -> list[list[str]]:
    """Per list, its overrides that are not in every list, ``+`` removed."""
    common = set.intersection(*(set(o) for o in override_lists)) if override_lists else set()
    return [[o.lstrip("+~") for o in overrides if o not in common] for overrides in override_lists]


def labels(groups: list[Group]) -> list[str]:
    """A label per group: its overrides that are not common to all the groups, preceded by the
    tag where tags differ; the folder name when that leaves nothing. A run that did
    not finish also names its seed."""
    tags_differ = len({g.tag for g in groups}) > 1
    result = []
    for group, parts in zip(groups, distinct_parts([g.overrides for g in groups])):
        if tags_differ and group.tag and not any(p.endswith(f"={group.tag}") for p in parts):
            parts.insert(0, group.tag)
        if not group.runs[0].finished and override_value(group.runs[0].overrides, "seed") is not None:
            parts.append(f"seed={group.seeds[0]}")
        # nothing sets the row apart: its tag, else the sweep's folder (seeds) or the run's
        folder = group.runs[0].path.parent if len(group.runs) > 1 else group.runs[0].path
        result.append(" ".join(parts) or group.tag or folder.name)
    return result
