"""The sweep's rows: one per start noise (rot_0 and trans_0 are the same start), named by the tag
when every point shares its other overrides."""

from __future__ import annotations

from pathlib import Path

from moomins.report.collect import Run
from moomins.report.groups import group_runs
from moomins.report.tables import sweep_points


def _run(name: str, rot: float, trans: float, seed: int) -> Run:
    return Run(path=Path(f"/runs/{name}/{seed}"), overrides=["+experiment=xyz_synth", f"+sweep={name}", f"seed={seed}"],
               config={"tag": "xyz_synth", "init": {"rot_deg": rot, "trans": trans}}, status="finished",
               metrics={"final": {"mre_deg": rot / 2, "mte": trans / 2, "chamfer": 1.0}})


def test_the_start_without_noise_is_one_point_of_the_tagged_dataset() -> None:
    runs = [_run(name, rot, trans, seed) for name, rot, trans in
            (("rot_0", 0, 0), ("rot_10", 10, 0), ("trans_0", 0, 0), ("trans_40", 0, 40)) for seed in (0, 1)]
    points = sweep_points(group_runs(runs))
    assert [(p.rot_deg, p.trans, p.axis) for p in points] == [(0, 0, "none"), (10, 0, "rotation"),
                                                              (0, 40, "translation")]
    assert all(p.dataset == "xyz_synth" and len(p.group.runs) == 2 for p in points)
    assert "+sweep=rot_0" in points[0].group.overrides  # the first one seen
