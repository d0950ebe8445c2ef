"""``python -m moomins.report RUN_DIR [RUN_DIR ...]``: the paper's Table 2 from finished runs.

Each run directory is one written by ``python -m moomins.train`` (its ``metrics.json``). The
table has one row per run — Init and final MRE (deg), MTE and d_c (scene units, mm for BOP
and synthetic scenes), steps and wall time — in the layout of Table 2 of the paper, as plain
text or as Markdown (``--markdown``) for an issue note or a README. A directory whose run has
not finished (a ``RUNNING`` marker, no ``metrics.json``, or a status other than finished) is
an error naming the directory, never a silently empty row. ``--json`` prints the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Optional

from moomins.errors import MoominsError

COLUMNS = ("run", "init MRE", "init MTE", "init d_c", "MRE", "MTE", "d_c", "steps", "time")


class ReportError(MoominsError):
    """A run directory that cannot be reported."""


def read_run(run_dir: Path) -> dict[str, Any]:
    """The metrics of a finished run; ReportError naming the directory otherwise."""
    run_dir = Path(run_dir)
    metrics_file = run_dir / "metrics.json"
    if (run_dir / "RUNNING").exists():
        raise ReportError(f"{run_dir}: the run has not finished (RUNNING marker present)")
    if not metrics_file.is_file():
        raise ReportError(f"{metrics_file}: not found (is {run_dir} a moomins run directory?)")
    try:
        metrics = json.loads(metrics_file.read_text())
    except json.JSONDecodeError as exc:
        raise ReportError(f"{metrics_file}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if metrics.get("status") != "finished":
        raise ReportError(f"{metrics_file}: status is {metrics.get('status')!r}, not 'finished'")
    return metrics


def table_row(name: str, metrics: dict[str, Any]) -> dict[str, Any]:
    """One row of Table 2: Init and final MRE/MTE/d_c, steps and seconds."""
    row: dict[str, Any] = {"run": name}
    for stage, prefix in (("init", "init "), ("final", "")):
        values = metrics.get(stage) or {}
        row[prefix + "MRE"] = values.get("mre_deg")
        row[prefix + "MTE"] = values.get("mte")
        row[prefix + "d_c"] = values.get("chamfer")
    row["steps"] = metrics.get("steps")
    row["time"] = metrics.get("seconds")
    # errors are in the ground truth's units (the run's own may be SfM units)
    row["units"] = metrics.get("error_units", metrics.get("units", "unknown"))
    return row


def _cell(key: str, value: Optional[float]) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if key == "steps":
        return str(int(value))
    if key == "time":
        return f"{value / 60:.1f} min" if value >= 60 else f"{value:.0f} s"
    if key == "run":
        return str(value)
    return f"{value:.2f}"


def format_table(rows: list[dict[str, Any]], markdown: bool = False) -> str:
    """Rows as an aligned text table, or as a Markdown table."""
    cells = [[_cell(k, row.get(k)) for k in COLUMNS] for row in rows]
    units = sorted({row["units"] for row in rows})
    header = list(COLUMNS)
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
    else:
        widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header)]
        lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
        lines += ["  ".join(c.rjust(w) for c, w in zip(cell, widths)) for cell in cells]
    lines.append(f"MRE in deg; MTE and d_c in {', '.join(units)} (Sim(3)-aligned, evo APE); time is wall time")
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m moomins.report", description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories of python -m moomins.train")
    parser.add_argument("--markdown", action="store_true", help="a Markdown table")
    parser.add_argument("--json", action="store_true", help="the rows as JSON")
    args = parser.parse_args(argv)
    try:
        rows = [table_row(run.name, read_run(run)) for run in args.runs]
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(rows, indent=2) if args.json else format_table(rows, markdown=args.markdown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
