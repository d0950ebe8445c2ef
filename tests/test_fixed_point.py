"""The fixed-point study (conf/experiment/fixed_point.yaml) on a tiny scene, with a real Trainer.fit.

The object fits with the poses held at the ground truth, then the poses are released at the
model's starting rates without decay: if the loss had its minimum away from the truth (a
pixel-centre offset, the mask band, the low-pass filter, the shading), or the starting pose rate
jittered the poses under dropout, the released poses would walk away from the GT.
"""

import json
from pathlib import Path

from moomins.build import build_schedule, callbacks_config, model_config
from moomins.datamodules.readers import load_scene
from moomins.pipeline import train_scene
from moomins.schedule import Schedule
from tests.conftest import compose_config


def _fixed_point_cfg(scene_dir: Path, steps: int, *extra: str):  # noqa: ANN202
    return compose_config([
        "+experiment=fixed_point", "model=moomins", "data=bop", f"data.scene_dir={scene_dir}", f"trainer.max_steps={steps}",
        "rasterizer=cpu", "model.surfels.count=400", "trainer.enable_progress_bar=false",
        "callbacks.mesh_eval.enabled=false", *extra,
    ])


def test_the_protocol_holds_the_poses_then_releases_them_without_decay(tiny_die_scene_dir: Path) -> None:
    cfg = _fixed_point_cfg(tiny_die_scene_dir, 600)
    assert cfg.init.rot_deg == 0 and cfg.init.trans == 0
    schedule = build_schedule(model_config(cfg), callbacks_config(cfg), 600, load_scene(cfg.data))
    assert isinstance(schedule, Schedule) and schedule.pose_start_step == 300
    held, released = schedule.phase(299), schedule.phase(300)
    assert not held.moves("pose_rotation") and not held.moves("pose_translation") and held.moves("means")
    assert released.moves("pose_rotation") and released.moves("pose_translation")
    for group in ("pose_rotation", "pose_translation"):
        start, end = schedule.lr_decay[group]
        assert start == end == cfg.model.lr[group]


def test_released_gt_poses_stay_near_the_truth(tiny_die_scene_dir: Path, tmp_path: Path) -> None:
    """A regression bound, not issue 11's criterion (MRE <= 0.3 deg 300 steps after the release),
    which is not met. The joint model (model=moomins, the one the study was made with; the default
    staged model's painted albedo gives 3.3 deg here): released at the starting pose rate (1e-3), the GT poses
    of this tiny scene (4 dice of ~25 px, 4 spp) walk to 1.9 deg in 150 steps (1.5 deg without
    Gaussian dropout), those of the demo scene to 0.75-0.93 deg in 100 (issue 11's note: the mask
    term and the Gaussian dropout move them most). The bound catches a convention error, which
    moves them much further (a poorly fitted object, e.g. without density control: 3 deg).
    """
    cfg = _fixed_point_cfg(tiny_die_scene_dir, 300)
    train_scene(cfg, load_scene(cfg.data), tmp_path)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["init"]["mre_deg"] < 1e-4  # float32 rounding of the GT poses
    assert metrics["final"]["mre_deg"] <= 2.5, metrics["final"]
