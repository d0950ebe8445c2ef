"""Bad input, per reader: each case raises SceneError naming the file at fault, and the
command line (``python -m moomins.train``) exits non-zero with that name and no traceback.

Each case is a function that writes a broken scene under ``root`` and returns the data config
and a string the message must contain.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from moomins.datamodules.readers import load_scene
from moomins.datamodules.readers.synthetic import MARKER, cache_key
from moomins.errors import SceneError
from tests.data.fixtures import write_bop_scene, write_photo_folder

REPO = Path(__file__).resolve().parents[3]
Case = Callable[[Path], tuple[dict, str]]


# ---------------------------------------------------------------------- bop
def _bop(root: Path, **kwargs) -> tuple[Path, dict]:
    scene_dir = write_bop_scene(root, **kwargs).scene_dir
    return scene_dir, {"reader": "bop", "scene_dir": str(scene_dir), "image_id": 0, "obj_id": 1}


def bop_missing_folder(root: Path) -> tuple[dict, str]:
    return {"reader": "bop", "scene_dir": str(root / "no_such_scene")}, "no_such_scene does not exist"


def bop_missing_gt_file(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    (scene_dir / "scene_gt.json").unlink()
    return cfg, "missing file " + str(scene_dir / "scene_gt.json")


def bop_missing_mask(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    (scene_dir / "mask_visib" / "000000_000002.png").unlink()
    return cfg, str(scene_dir / "mask_visib" / "000000_000002.png")


def bop_missing_image(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    (scene_dir / "rgb" / "000000.png").unlink()
    return cfg, str(scene_dir / "rgb" / "000000.png")


def bop_unreadable_image(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    (scene_dir / "rgb" / "000000.png").write_bytes(b"\x89PNG truncated")
    return cfg, "cannot read image " + str(scene_dir / "rgb" / "000000.png")


def bop_mask_size(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    cv2.imwrite(str(scene_dir / "mask_visib" / "000000_000001.png"), np.full((10, 12), 255, np.uint8))
    return cfg, str(scene_dir / "mask_visib" / "000000_000001.png") + " is 12x10 but the image is 200x150"


def bop_corrupt_json(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    (scene_dir / "scene_gt.json").write_text('{"0": [{"obj_id": 1,')
    return cfg, "corrupt JSON in " + str(scene_dir / "scene_gt.json")


def bop_corrupt_camera_json(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    (scene_dir / "scene_camera.json").write_text("{'0': nonsense}")
    return cfg, "corrupt JSON in " + str(scene_dir / "scene_camera.json")


def bop_obj_id_without_instance(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    return {**cfg, "obj_id": 9}, "scene_gt.json lists no instance of obj_id 9 in image 0 (objects present: 1, 2)"


def bop_empty_mask(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    cv2.imwrite(str(scene_dir / "mask_visib" / "000000_000003.png"), np.zeros((150, 200), np.uint8))
    return cfg, "mask " + str(scene_dir / "mask_visib" / "000000_000003.png") + " is empty"


def bop_corrupt_model(root: Path) -> tuple[dict, str]:
    scene_dir, cfg = _bop(root)
    (scene_dir.parents[1] / "models" / "obj_000001.ply").write_text("ply\nformat nonsense\n")
    return cfg, "cannot read model " + str(scene_dir.parents[1] / "models" / "obj_000001.ply")


# ---------------------------------------------------------------------- folder
def _folder(root: Path, **kwargs) -> tuple[Path, dict]:
    folder = write_photo_folder(root / "photo", **kwargs)["dir"]
    return folder, {"reader": "folder", "dir": str(folder)}


def folder_missing_folder(root: Path) -> tuple[dict, str]:
    return {"reader": "folder", "dir": str(root / "no_such_photo")}, "no_such_photo does not exist"


def folder_missing_camera(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root)
    (folder / "camera.json").unlink()
    return cfg, "missing file " + str(folder / "camera.json")


def folder_missing_image(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root)
    (folder / "image.png").unlink()
    return cfg, "missing file " + str(folder / "image.png")


def folder_unreadable_image(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root, image_ext=".jpg")
    (folder / "image.jpg").write_bytes(b"\xff\xd8\xff garbage")
    return cfg, "cannot read image " + str(folder / "image.jpg")


def folder_mask_size(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root)
    cv2.imwrite(str(folder / "masks" / "001.png"), np.full((45, 60), 255, np.uint8))
    return cfg, str(folder / "masks" / "001.png") + " is 60x45 but the image is 120x90"


def folder_corrupt_camera_json(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root)
    (folder / "camera.json").write_text('{"K": [[300, 0, 59.5], [0, 300')
    return cfg, "corrupt JSON in " + str(folder / "camera.json")


def folder_corrupt_camera_yaml(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root, camera_format="yaml")
    (folder / "camera.yaml").write_text("K: [[300, 0, 59.5]\n  - : : ]")
    return cfg, "corrupt YAML in " + str(folder / "camera.yaml")


def folder_camera_without_K(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root, camera={"focal": 300})
    return cfg, str(folder / "camera.json") + ": no intrinsics"


def folder_empty_mask(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root)
    cv2.imwrite(str(folder / "masks" / "001.png"), np.zeros((90, 120), np.uint8))
    return cfg, "mask masks/001.png is empty"


def folder_missing_amodal(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root, amodal=True)
    (folder / "amodal" / "001.png").unlink()
    return cfg, "missing file " + str(folder / "amodal" / "001.png")


def folder_label_image_without_instance(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root, masks="labels")
    cv2.imwrite(str(folder / "labels.png"), np.zeros((90, 120), np.uint8))
    return cfg, "label image " + str(folder / "labels.png") + " has no instance"


def folder_overlapping_masks(root: Path) -> tuple[dict, str]:
    folder, cfg = _folder(root)
    cv2.imwrite(str(folder / "masks" / "001.png"), np.full((90, 120), 255, np.uint8))
    return cfg, "visible masks masks/000.png and masks/001.png overlap"


# ---------------------------------------------------------------------- synthetic
def synthetic_corrupt_cache(root: Path) -> tuple[dict, str]:
    cfg = {"reader": "synthetic", "object": "die", "instances": 3, "width": 64, "height": 48,
           "seed": 0, "cache_dir": str(root / "cache"), "options": {}}
    entry = root / "cache" / cache_key("die", 3, 64, 48, 0, {})
    entry.mkdir(parents=True)
    (entry / MARKER).write_text("{broken")
    return cfg, "corrupt cache entry " + str(entry / MARKER)


CASES: list[Case] = [
    bop_missing_folder, bop_missing_gt_file, bop_missing_mask, bop_missing_image,
    bop_unreadable_image, bop_mask_size, bop_corrupt_json, bop_corrupt_camera_json,
    bop_obj_id_without_instance, bop_empty_mask, bop_corrupt_model,
    folder_missing_folder, folder_missing_camera, folder_missing_image, folder_unreadable_image,
    folder_mask_size, folder_corrupt_camera_json, folder_corrupt_camera_yaml,
    folder_camera_without_K, folder_empty_mask, folder_missing_amodal,
    folder_label_image_without_instance, folder_overlapping_masks,
    synthetic_corrupt_cache,
]
IDS = [case.__name__ for case in CASES]


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_bad_input_raises_scene_error_naming_the_file(tmp_path: Path, case: Case) -> None:
    cfg, expected = case(tmp_path)
    with pytest.raises(SceneError) as info:
        load_scene(cfg)
    assert expected in str(info.value)


# ---------------------------------------------------------------------- command line
def _overrides(cfg: dict) -> list[str]:
    args = [f"data={cfg['reader']}"]
    for key, value in cfg.items():
        if key == "reader":
            continue
        if isinstance(value, dict):
            args.append(f"data.{key}={json.dumps(value)}")
        elif isinstance(value, str):
            args.append(f"data.{key}='{value}'")  # quoted: paths hold characters Hydra parses
        else:
            args.append(f"data.{key}={value}")
    return args


@pytest.fixture(scope="module")
def cli_results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, str, str]]:
    """Every case through the ``python -m moomins.train`` code path, in one helper process
    (cli_driver.py: interpreter start-up is most of the cost); (exit code, stderr, expected)."""
    if not (REPO / "moomins" / "train.py").is_file():
        pytest.skip("moomins/train.py does not exist yet")
    jobs, expected = [], {}
    for case in CASES:
        root = tmp_path_factory.mktemp(case.__name__)
        cfg, expected[case.__name__] = case(root)
        jobs.append({"name": case.__name__, "argv": [*_overrides(cfg), "trainer.max_steps=0",
                                                     f"hydra.run.dir={root / 'run'}"]})
    work = tmp_path_factory.mktemp("cli")
    (work / "jobs.json").write_text(json.dumps(jobs))
    subprocess.run([sys.executable, str(Path(__file__).with_name("cli_driver.py")),
                    str(work / "jobs.json"), str(work / "results.json")],
                   cwd=REPO, env=_env(), check=True, timeout=300)
    results = json.loads((work / "results.json").read_text())
    return {name: (r["code"], r["stderr"], expected[name]) for name, r in results.items()}


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}


@pytest.mark.parametrize("name", IDS)
def test_bad_input_on_the_command_line(cli_results: dict, name: str) -> None:
    code, stderr, expected = cli_results[name]
    assert code != 0, stderr
    assert "Traceback" not in stderr, stderr
    assert expected in stderr, stderr


@pytest.mark.parametrize("case", [bop_missing_gt_file, folder_empty_mask], ids=["bop", "folder"])
def test_bad_input_in_a_real_python_dash_m_process(tmp_path: Path, case: Case) -> None:
    """The same, as its own ``python -m moomins.train`` process (what users type)."""
    if not (REPO / "moomins" / "train.py").is_file():
        pytest.skip("moomins/train.py does not exist yet")
    cfg, expected = case(tmp_path)
    process = subprocess.run([sys.executable, "-m", "moomins.train", *_overrides(cfg),
                              "trainer.max_steps=0", f"hydra.run.dir={tmp_path / 'run'}"],
                             cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120)
    assert process.returncode == 2, process.stderr
    assert "Traceback" not in process.stderr and expected in process.stderr
    assert process.stderr.startswith("error: ")
