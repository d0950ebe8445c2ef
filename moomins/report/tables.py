"""The report's tables in the paper's layouts, each as Markdown (to read) and CSV (to compute with).

* ``results``: Table 2, one row per group: Init and final MRE (deg), MTE and d_c (the ground
  truth's units), as mean ± std over seeds, with n, steps, time and status.
* ``ablation``: the ablation table: one row per ``+ablation=NAME`` and the ``none`` row (the runs
  with ``+ablation=none`` or no ablation override), a block of MRE / MTE / d_c per dataset (the
  other overrides); a cell is marked better (↓) or worse (↑) than the ``none`` row's (as shown,
  to 2 decimals).
* ``sweep``: the robustness sweep: final MRE / MTE / d_c against the initial rotation noise
  (deg) and translation noise, for runs launched with ``+sweep=rot_N`` / ``trans_N`` or with
  ``init.rot_deg`` / ``init.trans`` overrides (the magnitudes are read from the run's config).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from moomins.report.groups import METRICS, RESULTS, Group, Stat, distinct_parts, labels, override_key, override_value

# The paper's names of the ablation rows (conf/ablation/), in its order
ABLATIONS = {"no_mask_loss": "w/o L_m", "no_far": "w/o U_far", "no_near": "w/o U_near",
             "no_instance_dropout": "r_j = 0 %", "no_random_bg": "w/o rand bg", "no_removal": "w/o σ_r",
             "no_gaussian_dropout": "r_i = 0 %"}
SWEEP_KEYS = ("sweep", "init.rot_deg", "init.trans", "init.trans_rel")
FINAL = [(name, stage, key) for name, stage, key in METRICS if stage == "final"]


@dataclass
class Table:
    """A table as Markdown cells and as CSV records (numbers unformatted)."""

    name: str  # file stem
    title: str
    header: list[str]
    cells: list[list[str]] = field(default_factory=list)
    records: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        lines = [f"## {self.title}", "", "| " + " | ".join(self.header) + " |",
                 "|" + "|".join("---" for _ in self.header) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in self.cells]
        return "\n".join(lines + [""] + self.notes) + "\n"

    def write(self, out_dir: Path) -> tuple[Path, Path]:
        """``NAME.md`` and ``NAME.csv`` in ``out_dir``."""
        md, table_csv = out_dir / f"{self.name}.md", out_dir / f"{self.name}.csv"
        md.write_text(self.markdown())
        columns = list(dict.fromkeys(k for record in self.records for k in record))
        with table_csv.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
            writer.writeheader()
            writer.writerows(self.records)
        return md, table_csv


def number(value: Optional[float], digits: int = 2) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def cell(stat: Stat) -> str:
    """``mean ± std`` (``mean`` alone for one value, ``-`` for none)."""
    if stat.mean is None:
        return "-"
    return number(stat.mean) if stat.std is None else f"{number(stat.mean)} ± {number(stat.std)}"


def seconds(value: Optional[float]) -> str:
    if value is None:
        return "-"
    return f"{value / 60:.1f} min" if value >= 60 else f"{value:.0f} s"


def _units(groups: list[Group]) -> str:
    return ", ".join(sorted({g.units for g in groups if g.status == "finished"})) or "unknown"


def _stat_record(prefix: str, stat: Stat) -> dict[str, Any]:
    return {f"{prefix} mean": stat.mean, f"{prefix} std": stat.std}


def _notes(groups: list[Group]) -> list[str]:
    return [f"MRE in deg; MTE and d_c in {_units(groups)} (Sim(3)-aligned onto the ground truth); "
            "mean ± sample std (ddof 1) over the n seeds; time is wall time per run."]


def results_table(groups: list[Group]) -> Table:
    """Table 2: one row per group."""
    table = Table("results", "Results (the layout of Table 2)",
                  ["run", "n"] + [m[0] for m in RESULTS] + ["steps", "time", "status"],
                  notes=_notes(groups) + ["MRE sym: the final MRE with the object's symmetries (metrics.json's "
                                          "mre_sym_deg); MTE obj: the final error of the object positions in the "
                                          "camera frame (mte_obj); - for runs made before they existed."])
    for label, group in zip(labels(groups), groups):
        stats = [group.stat(stage, key) for _, stage, key in RESULTS]
        steps, time = group.top_level("steps"), group.top_level("seconds")
        status = group.status if group.status == "finished" else f"{group.status}: {group.message}"
        table.cells.append([label, str(len(group.runs))] + [cell(s) for s in stats]
                           + [number(steps.mean, 0), seconds(time.mean), status])
        record: dict[str, Any] = {"run": label, "overrides": " ".join(group.overrides), "n": len(group.runs),
                                  "seeds": " ".join(group.seeds), "status": group.status, "message": group.message}
        for (name, _, _), stat in zip(RESULTS, stats):
            record.update(_stat_record(name, stat))
        record.update({"steps": steps.mean, "seconds mean": time.mean, "seconds std": time.std,
                       "folders": " ".join(str(run.path) for run in group.runs)})
        table.records.append(record)
    return table


def _mark(stat: Stat, baseline: Optional[Stat]) -> tuple[str, str]:
    """(Markdown cell, comparison) of one ablation cell against the none row's."""
    if baseline is None or baseline.mean is None:
        return cell(stat), ""
    if stat.mean is None:
        return "fail ↑", "worse"
    # compared as shown (2 decimals), as the paper's colours are: no mark for an invisible difference
    shown, base = round(stat.mean, 2), round(baseline.mean, 2)
    if shown == base:
        return cell(stat), "equal"
    better = shown < base  # every metric here is an error: lower is better
    return f"{cell(stat)} {'↓' if better else '↑'}", "better" if better else "worse"


def _ablation_rows(groups: list[Group]) -> tuple[dict[str, dict[tuple, Group]], list[tuple]]:
    """{ablation name: {dataset key: group}} and the dataset keys, for the groups of datasets that
    have at least one ablation row (the rest: the ablation's overrides left out)."""
    rows: dict[str, dict[tuple, Group]] = {}
    for group in groups:
        name = override_value(group.overrides, "ablation") or "none"
        rest = tuple(o for o in group.overrides if override_key(o) != "ablation")
        current = rows.setdefault(name, {}).get(rest)
        if current is None or (group.status == "finished" and current.status != "finished"):
            rows[name][rest] = group
    datasets = list(dict.fromkeys(rest for name, row in rows.items() if name != "none" for rest in row))
    order = [n for n in ABLATIONS if n in rows] + sorted(n for n in rows if n not in ABLATIONS and n != "none")
    ordered = {name: rows[name] for name in order + (["none"] if "none" in rows else [])}
    return ordered, datasets


def ablation_table(groups: list[Group]) -> Optional[Table]:
    """The ablation table, or None without any ``+ablation=`` run other than none."""
    rows, datasets = _ablation_rows(groups)
    if not datasets:
        return None
    names = [" ".join(parts) or "" for parts in distinct_parts([list(d) for d in datasets])]
    header = ["ablation"] + [f"{name} {m[0]}".strip() for name in names for m in FINAL] + ["n"]
    table = Table("ablation", "Ablations (the layout of the ablation table)", header,
                  notes=_notes(groups) + ["↓ better than the none row, ↑ worse; fail: the run has no value."])
    for ablation, by_dataset in rows.items():
        shown = f"{ablation} ({ABLATIONS[ablation]})" if ablation in ABLATIONS else ablation
        row, record = [shown], {"ablation": ablation}
        for name, dataset in zip(names, datasets):
            group, baseline = by_dataset.get(dataset), rows.get("none", {}).get(dataset)
            for column, stage, key in FINAL:
                stat = group.stat(stage, key) if group is not None else Stat(None, None, 0)
                base = baseline.stat(stage, key) if baseline is not None and ablation != "none" else None
                text, comparison = _mark(stat, base) if group is not None else ("", "")
                row.append(text)
                prefix = f"{name} {column}".strip()
                record.update({**_stat_record(prefix, stat), f"{prefix} vs none": comparison})
        row.append(" ".join(str(len(by_dataset[d].runs)) if d in by_dataset else "-" for d in datasets))
        table.cells.append(row)
        table.records.append(record)
    return table


@dataclass
class SweepPoint:
    """One row of the robustness sweep."""

    dataset: str
    axis: str  # rotation | translation | both | none (0 / 0 belongs to both axes)
    rot_deg: float
    trans: float
    group: Group


def sweep_points(groups: list[Group]) -> list[SweepPoint]:
    """The groups launched as sweep points, with their noise magnitudes, sorted by axis and value."""
    swept = [g for g in groups if any(override_key(o) in SWEEP_KEYS for o in g.overrides)]
    rests = [[o for o in g.overrides if override_key(o) not in SWEEP_KEYS] for g in swept]
    points = []
    for group, parts in zip(swept, distinct_parts(rests)):
        init = group.runs[0].config.get("init") or {}
        rot, trans = float(init.get("rot_deg") or 0.0), float(init.get("trans") or 0.0)
        axis = "none" if rot == trans == 0 else "rotation" if trans == 0 else "translation" if rot == 0 else "both"
        # a sweep of one experiment has no distinguishing overrides: its tag names the dataset
        points.append(SweepPoint(" ".join(parts) or (group.tag or ""), axis, rot, trans, group))
    points = sorted(points, key=lambda p: (p.dataset, p.axis != "none", p.axis, p.rot_deg, p.trans))
    # rot_0 and trans_0 are the same start (no noise): one row and one bar per noise, the first seen
    unique: dict[tuple[str, float, float], SweepPoint] = {}
    for point in points:
        unique.setdefault((point.dataset, point.rot_deg, point.trans), point)
    return list(unique.values())


def sweep_table(groups: list[Group]) -> Optional[Table]:
    """The robustness sweep, or None without sweep runs."""
    points = sweep_points(groups)
    if not points:
        return None
    header = ["dataset", "rot noise (deg)", "trans noise", "n"] + [m[0] for m in FINAL] + ["status"]
    swept = [p.group for p in points]
    table = Table("sweep", "Robustness to the initial pose noise (the layout of Fig. 5)", header,
                  notes=_notes(swept) + [f"Translation noise in {_units(swept)}."])
    for point in points:
        stats = [point.group.stat(stage, key) for _, stage, key in FINAL]
        table.cells.append([point.dataset or "-", number(point.rot_deg, 0), number(point.trans, 0),
                            str(len(point.group.runs))] + [cell(s) for s in stats] + [point.group.status])
        record: dict[str, Any] = {"dataset": point.dataset, "axis": point.axis, "rot_deg": point.rot_deg,
                                  "trans": point.trans, "n": len(point.group.runs), "status": point.group.status}
        for (name, _, _), stat in zip(FINAL, stats):
            record.update(_stat_record(name, stat))
        table.records.append(record)
    return table


def table_row(name: str, metrics: dict[str, Any]) -> dict[str, Any]:
    """One run's row of Table 2 as numbers: Init and final MRE / MTE / d_c, steps, seconds, units
    (what ``python -m moomins.train`` prints at the end of a run)."""
    row: dict[str, Any] = {"run": name}
    for column, stage, key in METRICS:
        row[column] = (metrics.get(stage) or {}).get(key)
    row["steps"] = metrics.get("steps")
    row["time"] = metrics.get("seconds")
    # errors are in the ground truth's units (the run's own may be SfM units)
    row["units"] = metrics.get("error_units", metrics.get("units", "unknown"))
    return row
