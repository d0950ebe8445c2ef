"""Rasterizer benchmark: forward/backward time, pair throughput and peak memory per backend.

    python benchmarks/rasterizer.py [--backends torch,cpu,gsplat,dense] [--repeats 5]
        [--threads 2] [--device cpu|cuda] [--scaling] [--dense-pixels 256] [--json OUT]

Scenes are J instances x N surfels at W x H (``benchmarks/scenes.py``: surfels tangent to a sphere
of 36-70 px in the image, scale ~ nearest-neighbour spacing, instances on a grid). Every backend
gets the same scene and the same loss (a fixed random weighting of every output, passed as the
outputs' gradients so no loss op is timed), warm-up once, then ``--repeats`` timed runs; the
table shows medians. "pairs" is what the backend reports as
evaluated (``meta.n_pairs``; for the dense baseline H W M); "cpu ms" is the process CPU time
of forward + backward (all threads; on a shared machine it moves less than wall time). The dense baseline runs on a slice
of ``--dense-pixels`` pixels and is scaled linearly to the image (its cost is the same for every
pixel). Peak memory is the rise of the process's peak RSS over the run (CPU; reset through
/proc/self/clear_refs) or torch's peak allocation (CUDA). Default backends: every registered one
that runs here, plus the dense baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Optional

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dense_baseline import dense_slice  # noqa: E402
from scenes import BenchScene, instance_scene  # noqa: E402

from moomins.errors import MoominsError  # noqa: E402
from moomins.rasterizers import RasterInputs  # noqa: E402
from moomins.registry import RASTERIZERS  # noqa: E402

OUTPUTS = ("features", "alpha", "normal", "depth", "median_depth", "distortion")
# (J, N, W, H, instance diameter in px or None = fit the grid, at most 70 px)
DEFAULT_SCENES = [(20, 1000, 320, 240, None), (40, 2000, 320, 240, None), (61, 3000, 640, 480, None)]
# Linearity: J at fixed N and instance size; pixels for one scene seen at three resolutions
# (instance diameter proportional to the image, so pairs grow with the pixel count).
SCALING_JN = [(10, 2000, 320, 240, 36.0), (20, 2000, 320, 240, 36.0), (40, 2000, 320, 240, 36.0)]
SCALING_PX = [(20, 1000, 160, 120, 27.0), (20, 1000, 320, 240, 54.0), (20, 1000, 640, 480, 108.0)]


def _peak_rss_kb() -> Optional[int]:
    try:
        return int(re.search(r"VmHWM:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))
    except (OSError, AttributeError):
        return None


def _rss_kb() -> Optional[int]:
    try:
        return int(re.search(r"VmRSS:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))
    except (OSError, AttributeError):
        return None


def _trim_heap() -> None:
    """Return freed heap memory to the OS (glibc), so RSS is what is live before a measurement."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class PeakMemory:
    """Peak memory rise over a block: CUDA allocator peak, or the process peak RSS on CPU (heap
    trimmed first, so memory the allocator kept from earlier runs does not hide the rise)."""

    def __init__(self, device: str) -> None:
        self.device = device

    def __enter__(self) -> "PeakMemory":
        if self.device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.base = torch.cuda.memory_allocated()
        else:
            import gc

            gc.collect()
            _trim_heap()
            try:
                Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
            except OSError:
                pass
            self.base = (_rss_kb() or 0) * 1024
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.device == "cuda":
            torch.cuda.synchronize()
            self.peak = torch.cuda.max_memory_allocated() - self.base
        else:
            peak = _peak_rss_kb()
            self.peak = (peak * 1024 - self.base) if peak is not None else float("nan")


def _weights(inputs: RasterInputs, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    widths = {"features": inputs.features.shape[1], "normal": 3}
    w = {k: torch.randn(inputs.height, inputs.width, widths.get(k, 1), generator=g) for k in OUTPUTS}
    w["distortion"] = w["distortion"] * 1e3
    return {k: v.to(inputs.means.device, inputs.means.dtype) for k, v in w.items()}


def _leaves(inputs: RasterInputs) -> tuple[RasterInputs, list[torch.Tensor]]:
    """The inputs with fresh leaves for the differentiable tensors, and those leaves."""
    names = ("means", "quats", "scales", "opacities", "features")
    leaves = {name: getattr(inputs, name).detach().clone().requires_grad_(True) for name in names}
    return replace(inputs, **leaves), list(leaves.values())


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def time_backend(fn: Callable, scene: BenchScene, repeats: int, device: str) -> dict[str, float]:
    weights = _weights(scene.inputs)
    inputs, leaves = _leaves(scene.inputs)

    def step() -> tuple[float, float, float, float, float]:
        for leaf in leaves:
            leaf.grad = None
        _sync(device)
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = inputs.render(fn)
        _sync(device)
        t1 = time.perf_counter()
        # The loss sum_k <output_k, weight_k> without its own ops: the weights are the
        # outputs' gradients, so "bwd" times the rasterizer's backward only.
        torch.autograd.backward([getattr(out, k) for k in weights], list(weights.values()))
        _sync(device)
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1, t2 - t0, time.process_time() - c0, float(out.meta.n_pairs)

    step()  # warm-up (allocator, caches, compiled code)
    runs = []
    for _ in range(repeats):
        fwd, bwd, total, cpu, pairs = step()
        runs.append({"fwd": fwd, "bwd": bwd, "total": total, "cpu": cpu})
    # Peak memory in a separate, untimed run: the probe trims the heap first, which would make
    # a timed run pay for faulting its buffers back in.
    with PeakMemory(device) as mem:
        step()
    return _summary(runs, pairs, mem.peak)


def time_dense(scene: BenchScene, repeats: int, device: str, slice_pixels: int,
               threads: Optional[int] = None) -> dict[str, float]:
    weights = _weights(scene.inputs)
    inputs, leaves = _leaves(scene.inputs)
    flat = {k: w.reshape(inputs.width * inputs.height, -1) for k, w in weights.items()}
    n_px = inputs.width * inputs.height
    # A spread-out slice (every k-th pixel) so it sees objects and background alike.
    step = max(1, n_px // slice_pixels)
    pixels = torch.arange(0, n_px, step, device=inputs.means.device)[:slice_pixels]
    scale = n_px / pixels.shape[0]

    def loss_of(out: dict[str, torch.Tensor], ids: torch.Tensor) -> tuple[list, list]:
        return [out[k] for k in OUTPUTS], [flat[k][ids] for k in OUTPUTS]

    runs = []
    saved_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)

    def step() -> tuple[dict[str, float], float]:
        for leaf in leaves:
            leaf.grad = None
        c0 = time.process_time()
        r = dense_slice(*inputs.args(), inputs.background, inputs.near, inputs.far, pixels, loss_of)
        return r, time.process_time() - c0

    step()  # warm-up
    for _ in range(repeats):
        r, cpu = step()
        runs.append({"fwd": r["forward_s"] * scale, "bwd": r["backward_s"] * scale,
                     "total": (r["forward_s"] + r["backward_s"]) * scale, "cpu": cpu * scale})
    with PeakMemory(device) as mem:  # untimed, see time_backend
        step()
    torch.set_num_threads(saved_threads)
    return _summary(runs, r["pairs"] * scale, mem.peak)


def _summary(runs: list[dict[str, float]], pairs: float, peak: float) -> dict[str, float]:
    med = {k: statistics.median(r[k] for r in runs) for k in ("fwd", "bwd", "total", "cpu")}
    med["peak_mb"] = peak / 2**20
    med["pairs"] = pairs
    med["runs"] = len(runs)
    return med


def runnable_backends(device: str) -> dict[str, Callable]:
    """Every registered backend that renders a tiny scene here (others are reported, skipped)."""
    tiny = instance_scene(1, 50, 32, 24, channels=4).to(device)
    found = {}
    for name in RASTERIZERS.names():
        fn = RASTERIZERS.get(name)
        try:
            tiny.inputs.render(fn)
        except (MoominsError, RuntimeError, ImportError) as error:
            print(f"# skipping backend {name!r}: {str(error).splitlines()[0][:150]}")
            continue
        found[name] = fn
    return found


def _row(label: str, name: str, r: dict[str, float], dense_total: Optional[float], note: str = "") -> str:
    ratio = f"{dense_total / r['total']:.0f}x" if dense_total and name != "dense" else ("1x" if name == "dense" else "-")
    rate = r["pairs"] / r["total"] / 1e6 if r["total"] > 0 else float("nan")
    return (f"| {label} | {name} | {r['fwd'] * 1e3:.0f} | {r['bwd'] * 1e3:.0f} | {r['total'] * 1e3:.0f} "
            f"| {r['cpu'] * 1e3:.0f} | {r['pairs'] / 1e6:.1f} | {rate:.1f} | {r['peak_mb']:.0f} | {ratio} | {note} |")


HEADER = ("| scene (J x N @ W x H) | backend | fwd ms | bwd ms | total ms | cpu ms | pairs (M) | Mpairs/s "
          "| peak MB | speed-up vs dense | note |\n|---|---|---|---|---|---|---|---|---|---|---|")


def run_table(scenes: list[tuple], backends: dict[str, Callable], use_dense: bool,
              args: argparse.Namespace, results: list[dict]) -> None:
    print(HEADER)
    for j, n, w, h, diameter in scenes:
        diameter = diameter if diameter is not None else args.diameter
        scene = instance_scene(j, n, w, h, diameter_px=diameter).to(args.device)
        label = f"{j}x{n} @ {w}x{h}"
        dense = None
        if use_dense:
            dense = time_dense(instance_scene(j, n, w, h, diameter_px=diameter).to(args.device),
                               args.repeats, args.device, args.dense_pixels, args.dense_threads)
            sliced = (f"timed on {min(args.dense_pixels, w * h)} of {w * h} px, scaled "
                      f"x{w * h / min(args.dense_pixels, w * h):.0f}, {args.dense_threads or args.threads} thread(s)")
            print(_row(label, "dense", dense, None, sliced), flush=True)
            results.append({"scene": label, "backend": "dense", **dense})
        for name, fn in backends.items():
            r = time_backend(fn, instance_scene(j, n, w, h, diameter_px=diameter).to(args.device),
                             args.repeats, args.device)
            print(_row(label, name, r, dense["total"] if dense else None,
                       f"diameter {scene.diameter_px:.0f} px"), flush=True)
            results.append({"scene": label, "backend": name, **r})


def main(argv: Optional[list[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--backends", default=None, help="comma list of backends and/or 'dense' (default: all that run here + dense)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--dense-pixels", type=int, default=256, help="pixels the dense baseline is timed on")
    parser.add_argument("--dense-threads", type=int, default=None,
                        help="intra-op threads of the dense baseline (default: --threads); 1 is its "
                             "best setting on a loaded machine, so the speed-up is then conservative")
    parser.add_argument("--scaling", action="store_true", help="also the linearity tables (J, pixels)")
    parser.add_argument("--only-scaling", action="store_true")
    parser.add_argument("--diameter", type=float, default=None, help="instance diameter in px (default: fit the grid, <= 70)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    available = runnable_backends(args.device)
    wanted = args.backends.split(",") if args.backends else list(available) + ["dense"]
    use_dense = "dense" in wanted
    backends = {}
    for name in wanted:
        if name == "dense":
            continue
        if name not in available:
            print(f"# backend {name!r} not available here; left out")
            continue
        backends[name] = available[name]
    load = os.getloadavg()
    print(f"# torch {torch.__version__}, {args.threads} threads, device {args.device}, repeats {args.repeats}, "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, cpu count {os.cpu_count()}")
    results: list[dict] = []
    if not args.only_scaling:
        run_table(DEFAULT_SCENES, backends, use_dense, args, results)
    if args.scaling or args.only_scaling:
        print("\n# linearity in J (fixed N, fixed 36 px instances)")
        run_table(SCALING_JN, backends, False, args, results)
        print("\n# linearity in pixels (same scene, instances scale with the image)")
        run_table(SCALING_PX, backends, False, args, results)
    load = os.getloadavg()
    print(f"# load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
