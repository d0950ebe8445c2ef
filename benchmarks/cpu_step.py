"""Seconds per forward + backward of the ``cpu`` rasterizer (and optionally ``torch``) on the issue's
multi-instance scenes: J instances x N surfels of one canonical object (a sphere's surface) at a
grid of poses filling the image, features of width D.

    python benchmarks/cpu_step.py                       # the two target scenes, cpu only
    python benchmarks/cpu_step.py --backends cpu,torch  # with the torch backend in the same run
    python benchmarks/cpu_step.py --scenes 40x2000@320x240 --threads 1,2 --repeats 7

Prints a Markdown table per scene and backend: median wall milliseconds of forward + backward
(loss = sum of every output), the process CPU milliseconds per step (all threads; less distorted
than wall time on a shared machine), and the pixel-surfel pairs the backend evaluated per frame.
The load average is printed before and after. Never part of the test pass.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenes import fibonacci_sphere  # noqa: E402

from moomins.geometry import matrix_to_quaternion, quaternion_to_matrix  # noqa: E402
from moomins.rasterizers import RasterInputs  # noqa: E402
from moomins.registry import RASTERIZERS  # noqa: E402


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


def time_step(rasterize, scene: RasterInputs, repeats: int) -> tuple[float, float, int]:
    """Median wall seconds and CPU seconds of forward + backward (loss = sum of every output), and
    n_pairs. The first call (compilation, warm-up) is not timed."""
    leaves = {k: getattr(scene, k).clone().requires_grad_(True)
              for k in ("means", "quats", "scales", "opacities", "features")}
    scene = replace(scene, **leaves)
    samples, cpu, pairs = [], [], 0
    for _ in range(repeats + 1):
        for t in leaves.values():
            t.grad = None
        start, cpu_start = time.perf_counter(), time.process_time()
        out = scene.render(rasterize)
        loss = (out.features.sum() + out.alpha.sum() + out.normal.sum() + out.depth.sum()
                + out.median_depth.sum() + out.distortion.sum())
        loss.backward()
        samples.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cpu_start)
        pairs = out.meta.n_pairs
    return statistics.median(samples[1:]), statistics.median(cpu[1:]), pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backends", default="cpu")
    parser.add_argument("--scenes", default="40x2000@320x240,61x3000@640x480")
    parser.add_argument("--threads", default=str(min(2, os.cpu_count() or 1)))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--channels", type=int, default=3)
    parser.add_argument("--slow-scenes", default="40x2000@320x240",
                        help="scenes on which slow backends (torch) run; the others run only the rest")
    args = parser.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    print("| scene | backend | threads | pairs/frame | fwd+bwd ms (wall) | CPU ms/step |")
    print("| --- | --- | --- | --- | --- | --- |")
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
                seconds, cpu_seconds, pairs = time_step(RASTERIZERS.get(name), scene, 1 if slow else args.repeats)
                print(f"| {J}x{N} @ {W}x{H} | {name} | {threads} | {pairs / 1e6:.1f} M | {seconds * 1e3:.1f} "
                      f"| {cpu_seconds * 1e3:.1f} |", flush=True)
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
