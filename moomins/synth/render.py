"""Mitsuba 3 rendering of a synthetic scene: the RGB image, the labels and the amodal masks.

Camera conventions. The scene is modelled directly in the OpenCV camera frame (camera at
the identity, x right, y down, z forward, mm). Mitsuba's camera looks along +z with +y up and
+x to the LEFT, so its ``to_world`` is a half turn about z (diag(-1, -1, 1)). Mitsuba maps a
film position s in [0,1]^2 to the direction x/z = (2 s_x - 1) tan(fov_x / 2) (+ the principal
point shift) and samples pixel (u, v) at s = (u + 0.5, v + 0.5) / (W, H) for its centre; with
fx = W / (2 tan(fov_x / 2)) this is exactly the OpenCV centre (u, v) for K's cx = W/2 - 0.5
- ppx * W (and likewise for y). tests/synth/test_conventions.py checks it against K.

Labels are point-sampled at pixel centres (a ``stratified`` sampler with one un-jittered
sample and a box filter), which is the definition of a mask pixel used by
``moomins.eval.silhouette``: visible ids from the primitive index of one merged mesh (the
floor then every instance), camera z from the hit position, amodal masks from one cropped
render per instance alone. The RGB image integrates over each pixel (box filter, random
samples).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from moomins.errors import BackendUnavailableError, ConfigError
from moomins.synth.layout import Floor
from moomins.synth.model import ObjectModel

VARIANTS = ("auto", "scalar_rgb", "llvm_ad_rgb")
_PROBE = (
    "import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); mi.set_log_level(mi.LogLevel.Error);"
    "s = mi.load_dict(mi.cornell_box()); import numpy as np;"
    "img = np.array(mi.render(s, spp=2)); assert img.shape[-1] == 3"
)


@lru_cache(maxsize=None)
def _llvm_works() -> bool:
    """Whether the LLVM variant renders here. Probed in a child process because drjit
    aborts the whole process (not an exception) when it finds an LLVM too old for its IR."""
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


def resolve_variant(requested: str) -> str:
    """The Mitsuba variant to use: ``auto`` picks llvm_ad_rgb when it works, else scalar_rgb."""
    if requested not in VARIANTS:
        raise ConfigError(f"unknown variant={requested!r}; choose one of {', '.join(VARIANTS)}")
    if requested == "auto":
        return "llvm_ad_rgb" if _llvm_works() else "scalar_rgb"
    if requested == "llvm_ad_rgb" and not _llvm_works():
        raise BackendUnavailableError("variant=llvm_ad_rgb does not run here (no usable LLVM); use variant=scalar_rgb")
    return requested


def _mi(variant: str) -> Any:
    try:
        import mitsuba as mi
    except ImportError as e:  # pragma: no cover - the synth extra is not installed
        raise BackendUnavailableError("the synthetic generator needs mitsuba: pip install 'moomins[synth]'") from e
    if mi.variant() != variant:
        mi.set_variant(variant)
    mi.set_log_level(mi.LogLevel.Error)
    return mi


def _transform(mi: Any, M: np.ndarray) -> Any:
    return mi.ScalarTransform4f(np.asarray(M, float).tolist())


def _sensor(mi: Any, K: np.ndarray, width: int, height: int, sampler: dict,
            crop: tuple[int, int, int, int] | None = None) -> dict:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(fx - fy) > 1e-9 * fx or abs(K[0, 1]) > 0:
        raise ConfigError("Mitsuba's perspective camera needs square pixels (fx == fy, no skew)")
    film = {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"},
            "pixel_format": "rgb", "component_format": "float32"}
    if crop is not None:
        film.update(crop_offset_x=crop[0], crop_offset_y=crop[1], crop_width=crop[2], crop_height=crop[3])
    return {
        "type": "perspective",
        "fov_axis": "x",
        "fov": float(np.degrees(2 * np.arctan(width / (2 * fx)))),
        "principal_point_offset_x": float((width / 2 - 0.5 - cx) / width),
        "principal_point_offset_y": float((height / 2 - 0.5 - cy) / height),
        "near_clip": 1.0,
        "far_clip": 1e6,
        "to_world": _transform(mi, np.diag([-1.0, -1.0, 1.0, 1.0])),
        "film": film,
        "sampler": sampler,
    }


_CENTRE_SAMPLER = {"type": "stratified", "sample_count": 1, "jitter": False}


def _mesh(mi: Any, name: str, V: np.ndarray, F: np.ndarray, N: np.ndarray | None = None,
          uv: np.ndarray | None = None, bsdf: Any = None) -> Any:
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = bsdf
    if N is None:
        props["face_normals"] = True
    m = mi.Mesh(name, len(V), len(F), props, has_vertex_normals=N is not None, has_vertex_texcoords=uv is not None)
    p = mi.traverse(m)
    fl = type(p["vertex_positions"])
    p["vertex_positions"] = fl(np.ascontiguousarray(V, np.float32).ravel())
    p["faces"] = type(p["faces"])(np.ascontiguousarray(F, np.uint32).ravel())
    if N is not None:
        p["vertex_normals"] = fl(np.ascontiguousarray(N, np.float32).ravel())
    if uv is not None:
        p["vertex_texcoords"] = fl(np.ascontiguousarray(uv, np.float32).ravel())
    p.update()
    return m


def instance_mesh(mi: Any, name: str, model: ObjectModel, vertices: np.ndarray, R: np.ndarray, bsdf: Any) -> Any:
    """Mitsuba mesh of one instance: vertices (V,3) camera frame, R (3,3) its rotation."""
    # Mitsuba's bitmap lookup puts v = 0 at the TOP row (its PLY/OBJ loaders flip v on load);
    # the model's UVs are BOP's (v = 0 at the bottom), so meshes built here flip them.
    uv = None if model.uv is None else np.c_[model.uv[:, 0], 1.0 - model.uv[:, 1]]
    return _mesh(mi, name, vertices, model.faces, model.normals @ np.asarray(R).T, uv, bsdf)


@dataclass
class Lighting:
    """kind: 'studio' (environment + area light), 'uniform' (constant environment only) or
    'area' (area light + dim constant environment); env and light scale the radiances.

    azimuth, elevation (degrees, floor frame: azimuth 0 towards the image's right, 90 towards
    its top; elevation above the floor): where the area light stands, seen from the floor
    centre. None keeps the original place: 66.4 degrees up, at azimuth -35 or -145 (right or
    left below the image, by the scene's seed). env_rotation (degrees, counter-clockwise seen
    from above) turns the studio environment about the floor normal.
    """

    kind: str = "studio"
    env: float = 1.0
    light: float = 1.0
    azimuth: float | None = None
    elevation: float | None = None
    env_rotation: float = 0.0


LIGHTINGS = ("studio", "uniform", "area")


def _env_bitmap(rng: np.random.Generator, h: int = 64, w: int = 128) -> np.ndarray:
    """Lat-long studio environment (h, w, 3) float32, row 0 = straight up: a bright sky
    falling off towards the horizon plus a few soft 'windows' (so metal shows reflections)."""
    elev = np.pi / 2 - np.pi * (np.arange(h) + 0.5) / h
    azim = 2 * np.pi * (np.arange(w) + 0.5) / w
    E, A = np.meshgrid(elev, azim, indexing="ij")
    img = 0.12 + 0.38 * np.clip(np.sin(E), 0, None) ** 0.7
    img = np.where(E < 0, 0.08, img)
    d = np.stack([np.cos(E) * np.cos(A), np.sin(E), np.cos(E) * np.sin(A)], -1)
    for _ in range(3):
        e0, a0 = rng.uniform(0.35, 1.2), rng.uniform(0, 2 * np.pi)
        c = np.array([np.cos(e0) * np.cos(a0), np.sin(e0), np.cos(e0) * np.sin(a0)])
        img = img + 8.0 * np.exp(-(1 - d @ c) / 0.015)
    tint = np.array([1.0, 0.98, 0.94])
    return (img[..., None] * tint).astype(np.float32)


# The original area light's place in the floor frame, in camera distances: right (or left) of
# and below the image centre, high above the floor.
_LIGHT_PLACE = np.array([0.5, -0.35, 1.4])


def _light_position(distance: float, lighting: Lighting, side: int) -> np.ndarray:
    """Floor-frame position (mm) of the area light's centre."""
    if lighting.azimuth is None and lighting.elevation is None:
        return _LIGHT_PLACE * distance * np.r_[side, 1, 1]
    x, y, z = _LIGHT_PLACE * np.r_[side, 1, 1]
    az = np.deg2rad(lighting.azimuth) if lighting.azimuth is not None else np.arctan2(y, x)
    el = np.deg2rad(lighting.elevation) if lighting.elevation is not None else np.arctan2(z, np.hypot(x, y))
    r = distance * float(np.linalg.norm(_LIGHT_PLACE))  # the same distance as the original place
    return r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _emitters(mi: Any, floor: Floor, distance: float, lighting: Lighting, rng: np.random.Generator) -> dict:
    out: dict[str, Any] = {}
    if lighting.kind == "studio":
        a = np.deg2rad(lighting.env_rotation)
        turn = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        M = np.eye(4)  # envmap local +y (its "up") onto the floor normal, turned about it
        M[:3, :3] = floor.R @ (turn @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]))
        bmp = mi.Bitmap(_env_bitmap(rng) * lighting.env)
        out["env"] = {"type": "envmap", "bitmap": bmp, "to_world": _transform(mi, M)}
    else:
        level = 1.0 if lighting.kind == "uniform" else 0.15
        out["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [level * lighting.env] * 3}}
    if lighting.kind in ("studio", "area"):
        # A 300 mm square soft box aimed at the floor centre: soft shadows.
        side = int(rng.choice([-1, 1]))  # drawn whatever the options, so the draws stay aligned
        p = floor.R @ _light_position(distance, lighting, side) + floor.t
        z = floor.t - p
        z /= np.linalg.norm(z)
        x = np.cross(z, floor.R[:, 0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.c_[x, y, z] * 150.0
        T[:3, 3] = p
        radiance = 18.0 * lighting.light * (distance / 600.0) ** 2
        out["softbox"] = {"type": "rectangle", "to_world": _transform(mi, T),
                          "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [radiance] * 3}}}
    return out


def _floor_mesh(floor: Floor, half: float) -> tuple[np.ndarray, np.ndarray]:
    q = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    return q @ floor.R.T + floor.t, np.array([[0, 1, 2], [0, 2, 3]])


def _bsdf(mi: Any, model: ObjectModel, texture_path: Path | None) -> Any:
    f = model.finish
    if model.material == "metal":
        d: dict[str, Any] = {"type": "roughconductor", "material": f.conductor, "distribution": "ggx",
                             "alpha": f.roughness}
        if f.tint is not None:
            d["specular_reflectance"] = {"type": "rgb", "value": list(f.tint)}
        return mi.load_dict(d)
    refl: Any = {"type": "rgb", "value": model.colour.tolist()}
    if texture_path is not None:
        refl = {"type": "bitmap", "filename": str(texture_path), "filter_type": "bilinear", "wrap_mode": "clamp"}
    if model.material == "paper":
        return mi.load_dict({"type": "roughplastic", "distribution": "ggx", "alpha": f.roughness,
                             "diffuse_reflectance": refl, "specular_reflectance": 0.35})
    return mi.load_dict({"type": "roughplastic", "distribution": "ggx", "alpha": f.roughness,
                         "diffuse_reflectance": refl})


@dataclass
class SceneGeometry:
    """Posed geometry shared by every render: instance vertices (J,V,3) float32 camera frame
    in mm, the floor quad and the floor's half size (mm)."""

    instances: np.ndarray
    floor_vertices: np.ndarray
    floor_faces: np.ndarray


def scene_geometry(model: ObjectModel, poses: list[tuple[np.ndarray, np.ndarray]], floor: Floor,
                   floor_half: float) -> SceneGeometry:
    inst = np.stack([model.vertices @ R.T + t for R, t in poses]).astype(np.float32)
    fv, ff = _floor_mesh(floor, floor_half)
    return SceneGeometry(inst, fv.astype(np.float32), ff)


def render_rgb(model: ObjectModel, poses: list[tuple[np.ndarray, np.ndarray]], geom: SceneGeometry,
               K: np.ndarray, width: int, height: int, floor: Floor, distance: float, floor_rgb: tuple,
               lighting: Lighting, spp: int, max_depth: int, seed: int, texture_path: Path | None,
               variant: str) -> np.ndarray:
    """Path-traced image: (H, W, 3) float32 linear RGB (not clipped)."""
    mi = _mi(variant)
    rng = np.random.default_rng([seed, 1])
    bsdf = _bsdf(mi, model, texture_path)
    scene: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth)},
        "sensor": _sensor(mi, K, width, height, {"type": "independent", "sample_count": int(spp)}),
        "floor": _mesh(mi, "floor", geom.floor_vertices, geom.floor_faces,
                       bsdf=mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(floor_rgb)}})),
    }
    scene.update(_emitters(mi, floor, distance, lighting, rng))
    for j, (R, _) in enumerate(poses):
        scene[f"inst{j:04d}"] = instance_mesh(mi, f"inst{j}", model, geom.instances[j], R, bsdf)
    img = mi.render(mi.load_dict(scene), seed=int(seed), spp=int(spp))
    return np.array(img, dtype=np.float32)[..., :3]


def render_labels(model: ObjectModel, geom: SceneGeometry, K: np.ndarray, width: int, height: int,
                  variant: str) -> tuple[np.ndarray, np.ndarray]:
    """First surface at each pixel centre: instance index (H, W) int32 (-1 for the floor or
    nothing) and camera-frame z in mm (H, W) float64 (0 where nothing is hit)."""
    mi = _mi(variant)
    J, _, _ = geom.instances.shape
    V = np.concatenate([geom.floor_vertices, geom.instances.reshape(-1, 3)])
    nv = len(model.vertices)
    F = np.concatenate([geom.floor_faces] + [model.faces + len(geom.floor_vertices) + j * nv for j in range(J)])
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "aov", "aovs": "p:position,d:depth,i:prim_index"},
        "sensor": _sensor(mi, K, width, height, dict(_CENTRE_SAMPLER)),
        "all": _mesh(mi, "all", V, F),
    })
    out = np.array(mi.render(scene, spp=1), dtype=np.float64)
    hit = out[..., 3] > 0
    z = np.where(hit, out[..., 2], 0.0)
    prim = np.rint(out[..., 4]).astype(np.int64) - len(geom.floor_faces)
    inst = np.where(hit & (prim >= 0), prim // len(model.faces), -1).astype(np.int32)
    return inst, z


def render_amodal(model: ObjectModel, geom: SceneGeometry, K: np.ndarray, width: int, height: int,
                  variant: str, margin: int = 3) -> np.ndarray:
    """Each instance's own silhouette at pixel centres, ignoring the others: (J, H, W) bool.

    One render per instance, cropped to the K-projected box of its vertices plus ``margin`` px
    (a wrong camera convention would still show up as a mask shifted within the crop)."""
    mi = _mi(variant)
    J = geom.instances.shape[0]
    masks = np.zeros((J, height, width), bool)
    for j in range(J):
        q = geom.instances[j].astype(np.float64) @ K.T
        uv = q[:, :2] / q[:, 2:3]
        x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int) - margin, 0)
        x1 = min(int(np.ceil(uv[:, 0].max())) + margin, width - 1)
        y1 = min(int(np.ceil(uv[:, 1].max())) + margin, height - 1)
        if x1 < x0 or y1 < y0:
            continue
        crop = (int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1))
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "aov", "aovs": "d:depth"},
            "sensor": _sensor(mi, K, width, height, dict(_CENTRE_SAMPLER), crop=crop),
            "inst": _mesh(mi, "inst", geom.instances[j], model.faces),
        })
        d = np.array(mi.render(scene, spp=1))[..., 0]
        masks[j, y0:y1 + 1, x0:x1 + 1] = d > 0
    return masks
