"""The paper's experiments as configs: XYZ1-5 read XYZ-IBD through the bop reader's dataset root
(tested end to end on a generated scene laid out as XYZ-IBD), xyz_synth runs without the dataset,
and every GPU variant is the paper's schedule, with nothing of its CPU experiment's size left."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from moomins.train import CONFIG_DIR
from tests.conftest import compose_config
from tests.test_train_cli import REPO, TINY

EXPERIMENTS = Path(CONFIG_DIR) / "experiment"
XYZ = [f"xyz{i}" for i in range(1, 6)]
# XYZ-IBD's published validation scenes (bop_toolkit's dataset_params) and object ids
XYZIBD_VAL_SCENES = {0, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 54, 60, 65, 70}
XYZIBD_OBJECTS = {1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17}
GPU_VARIANTS = sorted(p.stem for p in EXPERIMENTS.glob("*_gpu.yaml"))
TINY_RUN = [*TINY, "callbacks.mesh_eval.enabled=false"]


def test_every_new_experiment_has_a_gpu_variant() -> None:
    for name in [*XYZ, "xyz_synth", "real1", "syn1", "syn1_gtinit"]:
        assert f"{name}_gpu" in GPU_VARIANTS, name
        cpu, gpu = compose_config([f"+experiment={name}"]), compose_config([f"+experiment={name}_gpu"])
        assert cpu.trainer.max_steps < 30000 and gpu.data.reader == cpu.data.reader
        assert OmegaConf.to_container(gpu.init) == OmegaConf.to_container(cpu.init)


@pytest.mark.parametrize("name", GPU_VARIANTS)
def test_a_gpu_variant_is_the_papers_full_schedule(name: str) -> None:
    cfg = compose_config([f"+experiment={name}"])
    paper = compose_config(["model=paper"]).model
    assert cfg.trainer.max_steps == 30000
    assert OmegaConf.to_container(cfg.model) == OmegaConf.to_container(paper)
    assert cfg.data.downscale == 1


def test_xyz1_to_5_are_five_objects_of_xyzibd_under_the_xyz_protocol() -> None:
    configs = [compose_config([f"+experiment={name}"]) for name in XYZ]
    assert len({c.data.obj_id for c in configs}) == 5
    for cfg in configs:
        data = cfg.data
        assert (data.reader, data.dataset, data.split, data.sensor, data.scene_dir) == ("bop", "xyzibd", "val", "xyz",
                                                                                         None)
        assert data.scene_id in XYZIBD_VAL_SCENES and data.obj_id in XYZIBD_OBJECTS
        assert (cfg.init.name, cfg.init.rot_deg, cfg.init.trans, cfg.init.radius) == ("gt_noise", 5.0, 30.0, 70.0)
        assert cfg.segmenter.name == "gt"
    synth = compose_config(["+experiment=xyz_synth"])
    assert OmegaConf.to_container(synth.init) == OmegaConf.to_container(configs[0].init)
    assert synth.data.options.layout == "xyzibd"


def _cli(jobs: list[dict], work: Path, env: dict[str, str]) -> dict[str, tuple[int, str]]:
    """(exit code, stderr) of ``python -m moomins.train`` per job, all in one helper interpreter."""
    (work / "jobs.json").write_text(json.dumps(jobs))
    subprocess.run([sys.executable, str(REPO / "tests" / "datamodules" / "readers" / "cli_driver.py"),
                    str(work / "jobs.json"), str(work / "results.json")], cwd=REPO, env=env, check=True, timeout=600)
    return {name: (r["code"], r["stderr"]) for name, r in json.loads((work / "results.json").read_text()).items()}


def test_xyz_experiments_run_end_to_end_on_a_scene_laid_out_as_xyzibd(tmp_path: Path) -> None:
    from moomins.synth import generate_scene
    from moomins.synth.export import write_xyzibd

    xyz1 = compose_config(["+experiment=xyz1"]).data
    generated = generate_scene("metal", instances=4, width=160, height=120, seed=3, out=tmp_path / "generated",
                               spp=4, variant="scalar_rgb", size=3.0, distance=1500.0)
    root = tmp_path / "xyzibd"
    write_xyzibd(generated, root, split=xyz1.split, scene_id=xyz1.scene_id, im_id=xyz1.image_id, obj_id=xyz1.obj_id)
    env = {key: value for key, value in os.environ.items() if key != "MOOMINS_XYZIBD"}
    env.update(PYTHONPATH=str(REPO), HYDRA_FULL_ERROR="0", MOOMINS_CACHE=str(tmp_path / "cache"))
    tiny_synth = ["data.width=160", "data.height=120", "data.instances=4", "+data.options.spp=4",
                  "+data.options.variant=scalar_rgb"]
    results = _cli([
        {"name": "absent", "argv": ["+experiment=xyz1", "trainer.max_steps=0", f"hydra.run.dir={tmp_path / 'absent'}"]},
        {"name": "xyz1", "argv": ["+experiment=xyz1", f"data.root={root}", "data.downscale=1", *TINY_RUN,
                                  f"hydra.run.dir={tmp_path / 'xyz1'}"]},
        {"name": "xyz_synth", "argv": ["+experiment=xyz_synth", *tiny_synth, *TINY_RUN,
                                       f"hydra.run.dir={tmp_path / 'xyz_synth'}"]},
    ], tmp_path, env)

    code, stderr = results["absent"]
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), stderr
    for words in ("XYZ-IBD", "https://huggingface.co/datasets/bop-benchmark/xyzibd", "MOOMINS_XYZIBD=ROOT",
                  "data.root=ROOT"):
        assert words in lines[0]
    for name in ("xyz1", "xyz_synth"):
        code, stderr = results[name]
        assert code == 0, stderr[-2000:]
        metrics = json.loads((tmp_path / name / "metrics.json").read_text())
        assert metrics["status"] == "finished" and metrics["steps"] == 3 and metrics["units"] == "mm"
        assert metrics["ground_truth"] is True and metrics["init"]["mre_deg"] is not None
        assert metrics["initialisation"] == {"name": "gt_noise", "rot_deg": 5.0, "trans": 30.0, "radius": 70.0,
                                             "outliers": []}
    assert (tmp_path / "cache").is_dir()  # xyz_synth generated its scene into the cache
