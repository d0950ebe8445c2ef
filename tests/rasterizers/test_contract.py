"""The contract's types (base.py): RasterInputs, functional(), check_inputs, RasterMeta."""

from __future__ import annotations

import inspect
from dataclasses import FrozenInstanceError, replace

import pytest
import torch

from moomins.errors import ConfigError
from moomins.rasterizers import RasterInputs, RasterMeta, RasterOutput, Rasterizer, get_rasterizer
from moomins.rasterizers.base import check_inputs, functional
from moomins.rasterizers.cpu import cpu_available
from tests.rasterizers import scenes


def test_inputs_cast_move_and_count() -> None:
    scene = scenes.mixed(0)
    f32 = scene.to(torch.float32)
    tensors = ("means", "quats", "scales", "opacities", "features", "K", "background")
    assert all(getattr(f32, name).dtype == torch.float32 for name in tensors)
    assert (f32.width, f32.height, f32.near, f32.far) == (scene.width, scene.height, scene.near, scene.far)
    assert scene.means.dtype == torch.float64  # a new value; the original is unchanged
    moved = scene.to(device="cpu")
    assert moved.means.dtype == torch.float64 and torch.equal(moved.means, scene.means)
    assert scenes.overlapping(0).to(torch.float32).background is None
    assert scene.n_surfels == scene.means.shape[0] == 30
    with pytest.raises(FrozenInstanceError):
        scene.near = 1.0  # type: ignore[misc]


def test_functional_packs_the_contract_arguments_into_one_value() -> None:
    seen = {}

    def render(inputs: RasterInputs, *, knob: int = 3) -> RasterOutput:
        """Docstring of the backend."""
        seen.update(inputs=inputs, knob=knob)
        return "rendered"  # type: ignore[return-value]

    rasterize = functional(render)
    scene = scenes.mixed(1)
    assert rasterize(*scene.args(), **scene.kwargs()) == "rendered"
    # == on the dataclasses compares field by field, the tensors by identity (tuple equality).
    assert seen["inputs"] == scene and seen["knob"] == 3
    rasterize(*scene.args()[:6], height=scene.height, width=scene.width, knob=5)
    assert seen["inputs"] == replace(scene, background=None, near=0.01, far=1e10) and seen["knob"] == 5
    rasterize(*scene.args(), None, 0.5, 9.0)  # background, near, far stay positional
    assert (seen["inputs"].near, seen["inputs"].far) == (0.5, 9.0)
    with pytest.raises(TypeError):
        rasterize(*scene.args(), tile=4)  # not an option of this backend
    contract = list(inspect.signature(Rasterizer.__call__).parameters)[1:]
    assert list(inspect.signature(rasterize).parameters) == contract + ["knob"]
    assert contract == ["means", "quats", "scales", "opacities", "features", "K", "width", "height",
                        "background", "near", "far"]
    assert rasterize.__name__ == "render" and rasterize.__doc__ == "Docstring of the backend."


@pytest.mark.parametrize("change, named", [
    (lambda s: {"quats": s.quats[:, :3]}, "quats"),
    (lambda s: {"opacities": s.opacities[:-1]}, "opacities"),
    (lambda s: {"features": s.features[:, :0]}, "features"),
    (lambda s: {"background": s.background[:1]}, "background"),
    (lambda s: {"K": s.K[:2]}, "K"),
    (lambda s: {"width": 0}, "image size"),
    (lambda s: {"near": 2.0, "far": 1.0}, "near < far"),
])
def test_check_inputs_names_the_argument(change, named: str) -> None:
    scene = scenes.mixed(2)
    check_inputs(scene)
    with pytest.raises(ConfigError, match=named):
        check_inputs(replace(scene, **change(scene)))


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_every_backend_fills_the_typed_meta(backend: str) -> None:
    if backend == "cpu" and not cpu_available():
        pytest.skip("the cpu rasterizer does not build here")
    scene = scenes.overlapping(3).to(torch.float32)
    out = scene.render(get_rasterizer(backend))
    meta = out.meta
    assert isinstance(meta, RasterMeta) and meta.backend == backend
    assert meta.centers.shape == (scene.n_surfels, 2) and not meta.centers.requires_grad
    assert torch.equal(meta.depths, scene.means[:, 2])
    assert isinstance(meta.n_pairs, int) and meta.n_pairs > 0
    centres = (scene.means @ scene.K.T)[:, :2] / scene.means[:, 2:3]
    assert torch.allclose(meta.centers, centres, atol=1e-4)
