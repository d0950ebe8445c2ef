"""Deferred shading: geometry of the reflected direction, the alpha mask, the warm-up, gradients."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from moomins.errors import ConfigError
from moomins.models.illumination import Illumination
from moomins.geometry import pixel_rays
from moomins.models.shading import DeferredShader, composite, reflected_direction

K_TINY = torch.tensor([[4.0, 0.0, 1.5], [0.0, 5.0, 1.0], [0.0, 0.0, 1.0]])


class SpyIllumination(Illumination):
    """A real far-field illumination that records how many points it was asked to shade."""

    def __init__(self) -> None:
        super().__init__(use_near=False, far={"face_size": 4})
        self.calls: list[int] = []

    def specular(self, points, directions, roughness):
        self.calls.append(points.shape[0])
        return super().specular(points, directions, roughness)


class RaisingIllumination(Illumination):
    def specular(self, points, directions, roughness):
        raise AssertionError("the warm-up must not touch the light")


def gbuffer(h: int = 3, w: int = 4, c: int = 3, dtype=torch.float32) -> dict:
    alpha = torch.rand(h, w, 1, dtype=dtype) * 0.8 + 0.15
    normal = F.normalize(torch.randn(h, w, 3, dtype=dtype) * 0.3 + torch.tensor([0.0, 0.0, -1.0], dtype=dtype), dim=-1)
    return {
        "albedo_pre": torch.rand(h, w, c, dtype=dtype) * alpha,
        "roughness_pre": torch.rand(h, w, 1, dtype=dtype) * alpha,
        "alpha": alpha,
        "normal": normal * alpha,
        "depth": torch.rand(h, w, 1, dtype=dtype) + 2.0,
        "K": K_TINY.to(dtype),
    }


def test_reflection_of_a_mirror_and_at_45_degrees() -> None:
    omega = F.normalize(torch.randn(10, 3), dim=-1)
    torch.testing.assert_close(reflected_direction(omega, omega), omega)  # n = ω gives w_o = ω
    theta = 0.3
    omega = torch.tensor([[math.sin(theta), 0.0, math.cos(theta)]])
    n = torch.tensor([[0.0, 0.0, 1.0]])
    torch.testing.assert_close(reflected_direction(omega, n), torch.tensor([[-math.sin(theta), 0.0, math.cos(theta)]]))


def test_pixel_rays_unproject_pixel_centres() -> None:
    rays = pixel_rays(K_TINY, 3, 4)
    depth = torch.rand(3, 4, 1) + 1.0
    pts = depth * rays
    proj = pts @ K_TINY.T
    ys, xs = torch.meshgrid(torch.arange(3.0), torch.arange(4.0), indexing="ij")
    torch.testing.assert_close(proj[..., 0] / proj[..., 2], xs)
    torch.testing.assert_close(proj[..., 1] / proj[..., 2], ys)
    torch.testing.assert_close(pts[..., 2:], depth)


def test_unshaded_pixels_are_left_alone_and_cost_nothing() -> None:
    g = gbuffer()
    low = torch.zeros(3, 4, dtype=torch.bool)
    low[0, 0] = low[1, 2] = low[2, 3] = True
    g["alpha"][low] = torch.tensor([0.0, 0.05, 0.01])[:, None]
    # Garbage where nothing is shaded must not leak into the result.
    for key in ("normal", "depth", "roughness_pre"):
        g[key][low] = float("nan")
    g["depth"].requires_grad_(True)
    g["normal"].requires_grad_(True)
    spy = SpyIllumination()
    out = DeferredShader(spy)(**g)
    assert torch.equal(out["mask"], ~low)
    assert spy.calls == [int((~low).sum())]
    assert torch.equal(out["color"][low], g["albedo_pre"][low])
    assert bool((out["specular"][low] == 0).all())
    assert bool(torch.isfinite(out["color"]).all())
    out["color"].sum().backward()
    assert bool((g["depth"].grad[low] == 0).all()) and bool((g["normal"].grad[low] == 0).all())
    assert bool(torch.isfinite(g["normal"].grad).all())


def test_diffuse_only_ignores_the_illumination() -> None:
    g = gbuffer()
    out = DeferredShader(RaisingIllumination(far={"face_size": 4}, near={"num_probes": 2, "num_sites": 8}))(
        **g, diffuse_only=True
    )
    assert out["color"] is g["albedo_pre"]
    assert bool((out["specular"] == 0).all())


def test_constant_light_adds_alpha_times_the_same_intensity_to_every_channel() -> None:
    g = gbuffer(c=3)
    shader = DeferredShader(Illumination(use_near=False, far={"face_size": 8, "init_value": 0.25}))
    out = shader(**g)
    torch.testing.assert_close(out["color"], g["albedo_pre"] + 0.25 * g["alpha"])
    grey = gbuffer(c=1)
    out = shader(**grey)
    assert out["color"].shape == (3, 4, 1)
    torch.testing.assert_close(out["color"], grey["albedo_pre"] + 0.25 * grey["alpha"])


def test_reflection_reads_the_cubemap_face_it_points_at() -> None:
    light = Illumination(use_near=False, far={"face_size": 4})
    with torch.no_grad():
        light.far.cubemap.copy_((torch.arange(6.0) + 1.0)[:, None, None].expand(6, 4, 4))
    K = torch.tensor([[10.0, 0.0, 1.0], [0.0, 10.0, 1.0], [0.0, 0.0, 1.0]])  # pixel (1, 1) looks along +z
    ones = torch.ones(3, 3, 1)
    g = {"albedo_pre": torch.zeros(3, 3, 1), "roughness_pre": torch.zeros(3, 3, 1), "alpha": ones,
         "depth": 2.0 * ones, "K": K}
    facing = torch.tensor([0.0, 0.0, -1.0]).expand(3, 3, 3)
    out = DeferredShader(light)(normal=facing, **g)
    assert float(out["specular"].detach()[1, 1]) == 6.0  # a mirror facing the camera reflects the view back: -Z
    tilted = F.normalize(torch.tensor([1.0, 0.0, -1.0]), dim=0).expand(3, 3, 3)
    out = DeferredShader(light)(normal=tilted, **g)
    assert float(out["specular"].detach()[1, 1]) == 1.0  # 45° about y: the view ray turns to +X


def test_shader_gradcheck_float64() -> None:
    torch.manual_seed(3)
    light = Illumination(far={"face_size": 4}, near={"num_probes": 4, "num_sites": 12, "sites_per_cell": 4,
                                                      "lookup_resolution": 2, "refresh_every": 0}).double()
    light.reset_probe_positions(torch.tensor([-1.0, -1.0, 1.0]), torch.tensor([1.0, 1.0, 4.0]),
                                torch.Generator().manual_seed(0))
    with torch.no_grad():
        light.far.cubemap.uniform_(0, 1)
        light.near.colours.uniform_(0, 1)
    g = gbuffer(2, 3, 3, torch.float64)
    g["roughness_pre"] = g["alpha"] * (torch.rand(2, 3, 1, dtype=torch.float64) * 0.3 + 0.6)
    shader = DeferredShader(light)
    keys = ("albedo_pre", "roughness_pre", "alpha", "normal", "depth")
    inputs = tuple(g[k].clone().requires_grad_(True) for k in keys)

    def f(*xs):
        return shader(**dict(zip(keys, xs)), K=g["K"])["color"]

    assert torch.autograd.gradcheck(f, inputs)


def test_composite_over_background() -> None:
    c_pre, alpha = torch.rand(3, 4, 3) * 0.5, torch.rand(3, 4, 1) * 0.5
    bg = torch.tensor([0.1, 0.5, 0.9])
    torch.testing.assert_close(composite(c_pre, alpha, bg), c_pre + (1 - alpha) * bg)


def test_shape_errors_name_the_argument() -> None:
    g = gbuffer()
    g["normal"] = g["normal"][..., :2]
    with pytest.raises(ConfigError, match="normal"):
        DeferredShader(None)(**g)


def test_nothing_to_shade() -> None:
    g = gbuffer()
    g["alpha"] = torch.zeros(3, 4, 1)
    light = Illumination(far={"face_size": 4}, near={"num_probes": 3, "num_sites": 16, "lookup_resolution": 2})
    out = DeferredShader(light)(**g)
    assert torch.equal(out["color"], g["albedo_pre"]) and not bool(out["mask"].any())
