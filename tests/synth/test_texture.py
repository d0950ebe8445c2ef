"""The rendered texture is the exported one, read with BOP's UV convention (v = 0 at the bottom)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from moomins.synth import bop_writer, render
from moomins.synth.layout import intrinsics
from moomins.synth.objects import make_box


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = c / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_box_front_renders_the_exported_texture_under_bop_uvs(tmp_path: Path) -> None:
    model = make_box()
    tex_path = bop_writer.write_model(tmp_path, model)
    assert tex_path is not None
    tex = cv2.imread(str(tex_path), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float64)
    W, H = 320, 240
    K = intrinsics(W, H, 750.0)
    R, t = np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 300.0])  # front (+z) faces the camera

    # Diffuse convex object under a constant unit environment: radiance = albedo exactly.
    mi = render._mi("scalar_rgb")
    bsdf = mi.load_dict({"type": "diffuse", "reflectance": {"type": "bitmap", "filename": str(tex_path)}})
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": render._sensor(mi, K, W, H, {"type": "independent", "sample_count": 64}),
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
        "box": render.instance_mesh(mi, "box", model, model.vertices @ R.T + t, R, bsdf),
    })
    img = np.array(mi.render(scene, seed=0), dtype=np.float64)[..., :3]

    # Independently of Mitsuba: the front-face point at each pixel centre and its BOP UV.
    front = np.nonzero(model.normals[:, 2] > 0.5)[0]
    A = np.c_[model.vertices[front, :2], np.ones(len(front))]
    uv_affine = np.linalg.lstsq(A, model.uv[front], rcond=None)[0]  # (x, y, 1) -> (u, v)
    vv, uu = np.mgrid[0:H, 0:W]
    d = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    z_face = t[2] - model.vertices[:, 2].max()
    p_cam = d * (z_face / d[:, 2:3])
    p_obj = (p_cam - t) @ R  # R^T (p - t)
    inside = (np.abs(p_obj[:, 0]) < 28) & (np.abs(p_obj[:, 1]) < 18)  # away from the edges
    uv = np.c_[p_obj[:, :2], np.ones(len(p_obj))] @ uv_affine

    def lookup(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        th, tw = tex.shape[:2]
        col = np.clip(np.rint(u * tw - 0.5), 0, tw - 1).astype(int)
        row = np.clip(np.rint((1.0 - v) * th - 0.5), 0, th - 1).astype(int)
        return _srgb_to_linear(tex[row, col])

    rendered = img.reshape(-1, 3)[inside]
    err = np.abs(rendered - lookup(uv[inside, 0], uv[inside, 1])).mean(1)
    err_flipped = np.abs(rendered - lookup(uv[inside, 0], 1.0 - uv[inside, 1])).mean(1)
    assert inside.sum() > 2000
    # Sharp print edges differ (pixel average vs point lookup); the bulk must agree.
    assert np.median(err) < 0.03, np.median(err)
    assert np.mean(err < 0.1) > 0.8
    assert np.median(err_flipped) > 3 * np.median(err) + 0.02
