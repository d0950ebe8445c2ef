"""Small synthetic scenes shared by the synth tests (generated once per test session)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from plyfile import PlyData

from moomins.synth import generate_scene

# Small but not tiny: at 320x240 a half-pixel shift costs a 25 px object ~10 % IoU.
SMALL = {
    "die": dict(object="die", instances=8, width=320, height=240),
    "metal": dict(object="metal", instances=12, width=320, height=240),
    "box": dict(object="box", instances=6, width=320, height=240),
    # The other metal part, in another finish under a moved light.
    "bushing": dict(object="metal", shape="bushing", print=2, instances=12, width=320, height=240,
                    light_azimuth=120.0, light_elevation=40.0),
}
COMMON = dict(spp=2, max_depth=3, variant="scalar_rgb")


@dataclass
class LoadedScene:
    """A BOP scene read back with a few lines of json/cv2/plyfile (not the moomins reader)."""

    path: Path
    K: np.ndarray
    depth_scale: float
    R: np.ndarray  # (J,3,3)
    t: np.ndarray  # (J,3) mm
    rgb: np.ndarray  # (H,W,3) uint8
    depth: np.ndarray  # (H,W) uint16
    amodal: np.ndarray  # (J,H,W) bool
    visible: np.ndarray  # (J,H,W) bool
    info: list
    vertices: np.ndarray
    faces: np.ndarray
    models_info: dict


def load_scene(path: Path) -> LoadedScene:
    cam = json.loads((path / "scene_camera.json").read_text())["0"]
    gt = json.loads((path / "scene_gt.json").read_text())["0"]
    info = json.loads((path / "scene_gt_info.json").read_text())["0"]
    rd = lambda p, flag=cv2.IMREAD_UNCHANGED: cv2.imread(str(p), flag)  # noqa: E731
    amodal = np.stack([rd(path / "mask" / f"000000_{j:06d}.png") for j in range(len(gt))]) > 0
    visible = np.stack([rd(path / "mask_visib" / f"000000_{j:06d}.png") for j in range(len(gt))]) > 0
    ply = PlyData.read(str(path / "models" / "obj_000001.ply"))
    v = ply["vertex"]
    return LoadedScene(
        path=path,
        K=np.array(cam["cam_K"]).reshape(3, 3),
        depth_scale=cam["depth_scale"],
        R=np.array([g["cam_R_m2c"] for g in gt]).reshape(-1, 3, 3),
        t=np.array([g["cam_t_m2c"] for g in gt]),
        rgb=rd(path / "rgb" / "000000.png", cv2.IMREAD_COLOR)[..., ::-1],
        depth=rd(path / "depth" / "000000.png"),
        amodal=amodal,
        visible=visible,
        info=info,
        vertices=np.c_[v["x"], v["y"], v["z"]].astype(np.float64),
        faces=np.stack(ply["face"]["vertex_indices"]).astype(np.int64),
        models_info=json.loads((path / "models" / "models_info.json").read_text())["1"],
    )


@pytest.fixture(scope="session")
def small_scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, LoadedScene]:
    root = tmp_path_factory.mktemp("synth")
    return {
        name: load_scene(generate_scene(seed=3, out=root / name, **kw, **COMMON))
        for name, kw in SMALL.items()
    }
