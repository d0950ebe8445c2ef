"""python -m moomins.report: Table 2 rows from run directories, and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from moomins.report import main


def _run(tmp_path: Path, name: str, **extra: object) -> Path:
    run = tmp_path / name
    run.mkdir()
    metrics = {"status": "finished", "units": "mm", "steps": 600, "seconds": 143.2,
               "init": {"mre_deg": 4.4787, "mte": 23.68, "chamfer": None},
               "final": {"mre_deg": 1.8304, "mte": 9.96, "chamfer": 1.31}}
    metrics.update(extra)
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run


def test_rows_in_the_layout_of_table_2(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    assert main([str(_run(tmp_path, "die")), str(_run(tmp_path, "metal", steps=1000)), "--markdown"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "| run | init MRE | init MTE | init d_c | MRE | MTE | d_c | steps | time |"
    assert out[2] == "| die | 4.48 | 23.68 | - | 1.83 | 9.96 | 1.31 | 600 | 2.4 min |"
    assert out[3].startswith("| metal |") and "| 1000 |" in out[3]
    assert "in mm" in out[-1]


def test_errors_of_an_sfm_run_are_in_the_ground_truths_units(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    assert main([str(_run(tmp_path, "syn1", units="sfm", error_units="mm"))]) == 0
    assert "MTE and d_c in mm" in capsys.readouterr().out


def test_unfinished_and_missing_runs_fail_naming_the_directory(tmp_path: Path) -> None:
    running = _run(tmp_path, "busy")
    (running / "RUNNING").write_text("")
    for bad, message in ((running, "has not finished"), (tmp_path / "nothing", "not found"),
                         (_run(tmp_path, "failed", status="failed"), "status is 'failed'")):
        result = subprocess.run([sys.executable, "-m", "moomins.report", str(bad)],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and message in result.stderr and str(bad) in result.stderr
        assert "Traceback" not in result.stderr
