"""Reproducibility, options and the command line of the generator, atomic scene folders."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from moomins.errors import BackendUnavailableError, ConfigError
from moomins.synth import generate_scene, render
from moomins.synth.__main__ import main
from moomins.synth.options import parse_args

TINY = dict(object="die", instances=4, width=160, height=120, spp=2, max_depth=2, variant="scalar_rgb")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_reproduces_every_file_and_another_seed_does_not(tmp_path: Path) -> None:
    a = _files(generate_scene(seed=5, out=tmp_path / "a", **TINY))
    b = _files(generate_scene(seed=5, out=tmp_path / "b", **TINY))
    c = _files(generate_scene(seed=6, out=tmp_path / "c", **TINY))
    assert a.keys() == b.keys()
    meta_a, meta_b = json.loads(a.pop("synth.json")), json.loads(b.pop("synth.json"))
    assert meta_a["options"].pop("out") != meta_b["options"].pop("out")
    assert meta_a == meta_b
    for k in a:  # PNG and JSON bytes alike: the render is deterministic for a seed
        assert a[k] == b[k], k
    assert a["scene_gt.json"] != c["scene_gt.json"]
    assert a["rgb/000000.png"] != c["rgb/000000.png"]


def test_synth_json_records_every_option(tmp_path: Path) -> None:
    out = generate_scene(seed=1, out=tmp_path / "s", tilt=20.0, **TINY)
    meta = json.loads((out / "synth.json").read_text())
    o = meta["options"]
    assert o["tilt"] == 20.0 and o["seed"] == 1 and o["instances"] == 4 and o["object"] == "die"
    assert meta["variant"] == "scalar_rgb"
    # The same options regenerate the same scene (the file is self-describing).
    o2 = dict(o, out=str(tmp_path / "again"))
    again = generate_scene(**o2)
    assert (again / "scene_gt.json").read_text() == (out / "scene_gt.json").read_text()


def test_resolution_scales_the_view(tmp_path: Path) -> None:
    big = generate_scene(seed=2, out=tmp_path / "big", **dict(TINY, width=320, height=240))
    K_big = np.array(json.loads((big / "scene_camera.json").read_text())["0"]["cam_K"]).reshape(3, 3)
    K_small = np.array(json.loads((generate_scene(seed=2, out=tmp_path / "small", **TINY) /
                                   "scene_camera.json").read_text())["0"]["cam_K"]).reshape(3, 3)
    assert K_big[0, 0] == pytest.approx(2 * K_small[0, 0])
    assert K_big[0, 2] == pytest.approx(159.5) and K_small[0, 2] == pytest.approx(79.5)
    assert K_small[1, 2] == pytest.approx(59.5)


def test_tilted_camera_still_matches_and_default_depth_is_the_floor(tmp_path: Path) -> None:
    from tests.synth.conftest import load_scene
    from moomins.eval.silhouette import mesh_silhouette

    s = load_scene(generate_scene(seed=4, out=tmp_path / "t", tilt=35.0, distance=500.0, **TINY))
    H, W = s.depth.shape
    for j in range(len(s.R)):
        p = mesh_silhouette(s.vertices, s.faces, s.K, s.R[j], s.t[j], H, W)
        assert (p ^ s.amodal[j]).sum() <= 3
    # Tilt about x: the floor recedes towards one image edge.
    d = s.depth.astype(float)
    assert abs(d[0].mean() - d[-1].mean()) > 100 / s.depth_scale * 0.5


@pytest.mark.parametrize("argv, needle", [
    (["object=cube", "out=X"], "unknown object='cube'"),
    (["object=die", "colour=red", "out=X"], "unknown option(s) colour"),
    (["object=die", "instances=many", "out=X"], "bad value instances='many'"),
    (["object=die", "instances=-3", "out=X"], "instances= must be >= 1"),
    (["object=die"], "out=DIR is required"),
    (["object"], "expected key=value"),
    (["variant=cuda", "out=X"], "variant= must be one of"),
])
def test_cli_rejects_bad_options_with_one_clear_line(argv, needle, capsys, tmp_path: Path) -> None:
    argv = [a.replace("out=X", f"out={tmp_path / 'x'}") for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_cli_writes_a_scene_and_refuses_to_clobber_it(tmp_path: Path, capsys) -> None:
    out = tmp_path / "scene"
    argv = [f"{k}={v}" for k, v in TINY.items()] + ["seed=0", f"out={out}"]
    assert main(argv) == 0
    assert "wrote die scene with 4 instances" in capsys.readouterr().out
    assert (out / "rgb" / "000000.png").is_file()
    assert cv2.imread(str(out / "rgb" / "000000.png")).shape == (120, 160, 3)
    assert main(argv) == 2
    assert "overwrite=true" in capsys.readouterr().err
    assert main(argv + ["overwrite=true"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_unwritable_out_is_a_config_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ConfigError, match="not a folder"):
        generate_scene(out=blocker, **TINY)
    with pytest.raises(ConfigError, match="cannot write"):
        generate_scene(out=blocker / "sub" / "scene", **TINY)


def test_a_failed_render_leaves_no_scene_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args, **kwargs):
        raise RuntimeError("renderer died")

    monkeypatch.setattr(render, "render_rgb", boom)
    with pytest.raises(RuntimeError):
        generate_scene(out=tmp_path / "s", **TINY)
    assert list(tmp_path.iterdir()) == []


def test_too_many_instances_for_the_view_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="lower instances="):
        generate_scene(out=tmp_path / "s", **dict(TINY, instances=400))


def test_variant_auto_falls_back_to_scalar(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(render, "_llvm_works", lambda: False)
    assert render.resolve_variant("auto") == "scalar_rgb"
    with pytest.raises(BackendUnavailableError):
        render.resolve_variant("llvm_ad_rgb")
    monkeypatch.setattr(render, "_llvm_works", lambda: True)
    assert render.resolve_variant("auto") == "llvm_ad_rgb"


def test_parse_args_types() -> None:
    o = parse_args(["object=box", "instances=5", "floor=0.1,0.2,0.3", "overwrite=yes", "out=/tmp/x", "tilt=12.5"])
    assert o.instances == 5 and o.floor == (0.1, 0.2, 0.3) and o.overwrite is True and o.tilt == 12.5
    assert parse_args(["object=metal", "out=/tmp/x"]).instances == 30
