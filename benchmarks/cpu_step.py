"""Seconds per forward + backward of the ``cpu`` rasterizer (and optionally ``torch``) on the issue's
multi-instance scenes: J instances x N surfels of one canonical object (a sphere's surface) at a
grid of poses filling the image, features of width D.

    python benchmarks/cpu_step.py                       # the two target scenes, cpu only
    python benchmarks/cpu_step.py --backends cpu,torch  # with the torch backend in the same run
    python benchmarks/cpu_step.py --scenes 40x2000@320x240 --threads 1,2 --repeats 7
    python benchmarks/cpu_step.py --base main           # ratio to main's cpu sources (default)
    python benchmarks/cpu_step.py --base ''             # no base library

Prints a Markdown table per scene and backend: median wall milliseconds of forward + backward
(loss = sum of every output), the process CPU milliseconds per step (all threads; less distorted
than wall time on a shared machine), and the pixel-surfel pairs the backend evaluated per frame.
For the cpu backend, ``--base REF`` also builds the cpu sources of the git revision REF into their
own cache folder (``<cache>/cpu_rasterizer_base``; the build cache is keyed by a hash of sources
and flags) and times them interleaved with the working tree's, step by step in the same process,
so that load on a shared machine hits both alike: the table adds the base's median and the
median of the per-step ratios (working tree / base; below 1 is faster). The machine and the load
average are printed before and after. Never part of the test pass.
"""

from __future__ import annotations

import argparse
import math
import os
import contextlib
import importlib.util
import io
import platform
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import fibonacci_sphere  # noqa: E402

import moomins.rasterizers.cpu.function as cpu_function  # noqa: E402
from moomins.geometry import matrix_to_quaternion, quaternion_to_matrix  # noqa: E402
from moomins.rasterizers import RasterInputs  # noqa: E402
from moomins.rasterizers.cpu.build import cache_root  # noqa: E402
from moomins.registry import RASTERIZERS  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CPU_PACKAGE = "moomins/rasterizers/cpu"


def multi_instance_scene(instances: int, surfels: int, width: int, height: int, channels: int = 3,
                         seed: int = 0) -> RasterInputs:
    """J copies of one spherical surfel object at random rotations on a grid in front of the camera."""
    gen = torch.Generator().manual_seed(seed)
    # Canonical object: N surfels on a unit sphere (Fibonacci lattice), tangent to it, sized to cover it.
    normal = fibonacci_sphere(surfels)
    radius = 1.0
    spacing = radius * math.sqrt(4 * math.pi / surfels)
    scale = torch.full((surfels, 2), 0.6 * spacing, dtype=torch.float64)
    scale = scale * (0.8 + 0.4 * torch.rand(surfels, 2, generator=gen, dtype=torch.float64))
    # Rotation whose third column is the normal.
    helper = torch.where(normal[:, 2:3].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64),
                         torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    t_u = torch.nn.functional.normalize(torch.linalg.cross(helper, normal), dim=-1)
    t_v = torch.linalg.cross(normal, t_u)
    rot_obj = torch.stack([t_u, t_v, normal], dim=-1)
    opac = 0.5 + 0.45 * torch.rand(surfels, generator=gen, dtype=torch.float64)
    feats = torch.rand(surfels, channels, generator=gen, dtype=torch.float64)

    cols = math.ceil(math.sqrt(instances * width / height))
    rows = math.ceil(instances / cols)
    focal = 1.1 * width
    depth = 2.2 * radius * cols * focal / width  # instances just touch across the image
    means, rots = [], []
    for j in range(instances):
        r, c = divmod(j, cols)
        cx = ((c + 0.5) / cols - 0.5) * width / focal * depth
        cy = ((r + 0.5) / rows - 0.5) * height / focal * depth
        R = quaternion_to_matrix(torch.randn(4, generator=gen, dtype=torch.float64))
        t = torch.tensor([cx, cy, depth + 0.3 * radius * float(torch.randn(1, generator=gen))], dtype=torch.float64)
        means.append(normal * radius @ R.T + t)
        rots.append(R @ rot_obj)
    means = torch.cat(means)
    rots = torch.cat(rots)
    quats = matrix_to_quaternion(rots)
    K = torch.tensor([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    f32 = torch.float32
    return RasterInputs(means=means.to(f32), quats=quats.to(f32), scales=scale.repeat(instances, 1).to(f32),
                        opacities=opac.repeat(instances).to(f32), features=feats.repeat(instances, 1).to(f32),
                        K=K.to(f32), width=width, height=height,
                        background=torch.rand(channels, generator=gen).to(f32),
                        near=0.05 * depth, far=100.0 * depth)


def load_base_library(ref: str):
    """The cpu library built from revision ``ref``'s sources (its own build.py, so its own source
    and header lists), cached under ``<cache>/cpu_rasterizer_base``. The C ABI must match this
    tree's ``abi.py`` (the library checks the structs' sizes)."""
    commit = subprocess.run(["git", "rev-parse", "--verify", f"{ref}^{{commit}}"], cwd=REPO, check=True,
                            capture_output=True, text=True).stdout.strip()
    archive = subprocess.run(["git", "archive", "--format=tar", commit, CPU_PACKAGE], cwd=REPO, check=True,
                             capture_output=True).stdout
    with tempfile.TemporaryDirectory(prefix="moomins_base_cpu_") as tmp:
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(tmp)
        spec = importlib.util.spec_from_file_location("moomins_base_cpu_build", Path(tmp) / CPU_PACKAGE / "build.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # its dataclasses look their module up
        spec.loader.exec_module(module)
        return commit, module.load_library(cache_dir=cache_root() / "cpu_rasterizer_base")


@contextlib.contextmanager
def using_library(built):
    """Plans created inside use ``built`` (their forward and backward follow the plan's library)."""
    saved = cpu_function.load_library
    cpu_function.load_library = lambda: built
    try:
        yield
    finally:
        cpu_function.load_library = saved


def one_step(rasterize, scene: RasterInputs, leaves: dict) -> tuple[float, float, int]:
    """Wall and CPU seconds of one forward + backward (loss = sum of every output), and n_pairs."""
    for t in leaves.values():
        t.grad = None
    start, cpu_start = time.perf_counter(), time.process_time()
    out = scene.render(rasterize)
    loss = (out.features.sum() + out.alpha.sum() + out.normal.sum() + out.depth.sum()
            + out.median_depth.sum() + out.distortion.sum())
    loss.backward()
    return time.perf_counter() - start, time.process_time() - cpu_start, out.meta.n_pairs


def time_steps(rasterize, scene: RasterInputs, repeats: int, base=None) -> dict:
    """Medians over ``repeats`` steps after one untimed warm-up (compilation, first allocations):
    wall and CPU seconds, n_pairs, and with a ``base`` library the same for it, each repeat timing
    both back to back (alternating which goes first), and the median per-repeat wall ratio."""
    leaves = {k: getattr(scene, k).clone().requires_grad_(True)
              for k in ("means", "quats", "scales", "opacities", "features")}
    scene = replace(scene, **leaves)
    runs = {"new": contextlib.nullcontext}
    if base is not None:
        runs["base"] = lambda: using_library(base)
    samples = {name: [] for name in runs}
    pairs = {}
    for rep in range(repeats + 1):
        order = list(runs) if rep % 2 == 0 else list(reversed(runs))
        for name in order:
            with runs[name]():
                wall, cpu, pairs[name] = one_step(rasterize, scene, leaves)
            if rep > 0:
                samples[name].append((wall, cpu))
    result = {}
    for name, got in samples.items():
        result[name] = (statistics.median(w for w, _ in got), statistics.median(c for _, c in got), pairs[name])
    if base is not None:
        result["ratio"] = statistics.median(n[0] / b[0] for n, b in zip(samples["new"], samples["base"]))
        result["cpu_ratio"] = statistics.median(n[1] / b[1] for n, b in zip(samples["new"], samples["base"]))
    return result


def machine() -> str:
    """CPU model, logical cores, and the widest SIMD the native build gets."""
    info: dict[str, str] = {}
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as handle:
        for line in handle:
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    flags = info.get("flags", "").split()
    simd = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    return f"{info.get('model name', platform.machine())}, {os.cpu_count()} logical cores, {simd}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backends", default="cpu")
    parser.add_argument("--scenes", default="20x2000@320x240,20x20000@320x240,40x2000@640x480,40x20000@640x480")
    parser.add_argument("--threads", default=str(min(2, os.cpu_count() or 1)))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--channels", type=int, default=4)
    parser.add_argument("--base", default="main",
                        help="git revision whose cpu sources the cpu backend is compared with ('' for none)")
    parser.add_argument("--slow-scenes", default="20x2000@320x240",
                        help="scenes on which slow backends (torch) run; the others run only the rest")
    args = parser.parse_args()
    base = None
    if args.base:
        commit, base = load_base_library(args.base)
        print(f"base: {args.base} = {commit[:10]} -> {base.path}")
    print(f"machine: {machine()}")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("| scene | backend | threads | pairs/frame | fwd+bwd ms (wall) | CPU ms/step | base ms (wall) "
          "| ratio vs base (wall) | ratio vs base (CPU) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for spec in args.scenes.split(","):
        counts, size = spec.split("@")
        J, N = map(int, counts.split("x"))
        W, H = map(int, size.split("x"))
        scene = multi_instance_scene(J, N, W, H, args.channels)
        for threads in map(int, args.threads.split(",")):
            torch.set_num_threads(threads)
            for name in args.backends.split(","):
                slow = name == "torch"
                if slow and spec not in args.slow_scenes.split(","):
                    continue
                got = time_steps(RASTERIZERS.get(name), scene, 1 if slow else args.repeats,
                                 base if name == "cpu" else None)
                seconds, cpu_seconds, pairs = got["new"]
                extra = "| | |"
                if "base" in got:
                    extra = f"| {got['base'][0] * 1e3:.1f} | {got['ratio']:.3f} | {got['cpu_ratio']:.3f} |"
                print(f"| {J}x{N} @ {W}x{H} | {name} | {threads} | {pairs / 1e6:.2f} M | {seconds * 1e3:.1f} "
                      f"| {cpu_seconds * 1e3:.1f} {extra}", flush=True)
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
