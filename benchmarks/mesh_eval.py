"""Benchmark of the mesh evaluation: this tree's code against a baseline revision, per stage.

What a run does at "init" and "final" (``moomins.callbacks.mesh_eval.MeshEvaluator`` at the
callback's default settings), timed stage by stage: depth renders, TSDF fusion, marching
cubes, largest component, ICP, distances (the Chamfer call minus its ICP) and the rest (the
PLY write, glue). Each run is a subprocess whose ``PYTHONPATH`` is either this tree or the
baseline's ``moomins`` package (``git archive REV``), so the old code runs exactly as it was;
new and old runs alternate, so that the machine's drifting load falls on both. The stages are
timed by wrapping the functions ``moomins.eval.mesh`` and ``moomins.eval.chamfer`` call them by.
Both versions see the same inputs in the same run.

Cases (surfels of the canonical object, its GT mesh, the pose alignment the callback gets):

* ``demo-init``, ``die640-init``, ``metal-init``, ``bushing-init``: the initial sphere
  (``sphere_surfels``, 2000 surfels, made opaque as at "init") against the GT die, hexagon nut
  and bushing, from the alignment of noisy initial poses (demo: the one measured in the demo run).
* ``die640-final``, ``metal-final``: 16 500 / 20 000 surfels sampled on the GT surface with
  noise, tilt and 0.3 % floaters (a fitted object's surfels; the floaters leave scraps).
* ``bushing-far``: a ~130k-vertex estimate (die-shaped surfels) against the bushing's
  2048-vertex GT of few large triangles, 0.3 radii off: the case that ran for more than 12 minutes.
* ``--run DIR``: the final surfels of a finished run (canonical.ply), its scene's GT mesh and
  the alignment of its poses.json (e.g. ``python -m moomins.train +experiment=demo``); and the
  same surfels against the bushing, 0.3 radii off (``run:DIR@bushing``: a real ~300k-vertex mesh
  far from a GT of few large triangles).

    python benchmarks/mesh_eval.py [--baseline REV] [--repeats 3] [--baseline-repeats N]
                                   [--cases a,b] [--run DIR] [--timeout S] [--baseline-timeout S]
                                   [--json out.json]

Not part of the tests; 2 shared cores make absolute times noisy: compare the ratios. The CPU
column is the worker's process time (all its threads) over the evaluation: on busy cores it
is closer than the wall time to what an idle machine takes for the single-threaded stages.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

STAGES = ("render", "fusion", "marching_cubes", "components", "icp", "distances", "other")
# Stage name -> (module, function) that stage is timed by (same names in old and new code).
TIMED = {"render": ("moomins.eval.mesh", "render_depths"), "fusion": ("moomins.eval.mesh", "fuse"),
         "marching_cubes": ("moomins.eval.mesh", "extract_surface"),
         "components": ("moomins.eval.mesh", "largest_component"),
         "icp": ("moomins.eval.chamfer", "icp_similarity")}
DEMO_INIT_ALIGNMENT = (0.99387, 2.11, (-0.426, -0.658, -4.588))  # s, degrees, t (mm): the demo run's


# ----------------------------------------------------------------------------- cases

def _rotation(degrees: float, seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.random.default_rng(seed).normal(size=3)
    return Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).as_matrix()


def _bushing() -> tuple[np.ndarray, np.ndarray]:
    """A plain bushing (tube 30 mm across, 16 bore, 20 long) of 2048 vertices: 4096 long, thin
    triangles, as the bushing pile's GT model has."""
    import trimesh

    tube = trimesh.creation.annulus(r_min=8.0, r_max=15.0, height=20.0, sections=512)
    return np.asarray(tube.vertices), np.asarray(tube.faces)


def _gt(name: str) -> tuple[np.ndarray, np.ndarray]:
    from moomins.synth.metal_parts import make_nut
    from moomins.synth.objects import make_die

    if name == "bushing":
        return _bushing()
    model = make_die() if name == "die" else make_nut()
    return model.vertices, model.faces


def sphere_case(gt: str, radius_scale: float, degrees: float, shift_rel: float, seed: int) -> dict:
    """The initial sphere (radius_scale x the GT radius) and an alignment that is off by
    ``degrees`` and ``shift_rel`` GT radii (noisy initial poses)."""
    from moomins.models.initialisers import sphere_surfels

    V, F = _gt(gt)
    radius = float(np.linalg.norm(V - V.mean(0), axis=1).max())
    surfels = sphere_surfels(radius_scale * radius, 2000).activated()
    shift = np.random.default_rng(seed).normal(size=3)
    alignment = (0.99, _rotation(degrees, seed), shift_rel * radius * shift / np.linalg.norm(shift))
    return _case("init", surfels, V, F, alignment)


def surface_case(gt: str, on: str, count: int, degrees: float, shift_rel: float, seed: int) -> dict:
    """``count`` surfels sampled on the surface of ``on`` (scaled to the GT's radius) with normal
    noise (0.5 % of the radius), tilt and 0.3 % floaters (0.05-0.2 radii off the surface: scraps
    beside the object), against the GT ``gt``."""
    import torch
    import trimesh

    from moomins.models.initialisers import frames_with_normal, nearest_neighbour_scale

    Vg, Fg = _gt(gt)
    V, F = _gt(on)
    radius_gt = float(np.linalg.norm(Vg - Vg.mean(0), axis=1).max())
    V = (V - V.mean(0)) * radius_gt / float(np.linalg.norm(V - V.mean(0), axis=1).max())
    rng = np.random.default_rng(seed)
    mesh = trimesh.Trimesh(V, F, process=False)
    points, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    normals = mesh.face_normals[face] + rng.normal(scale=0.1, size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = points + mesh.face_normals[face] * rng.normal(scale=0.005 * radius_gt, size=(count, 1))
    floaters = rng.random(count) < 0.003
    lift = rng.uniform(0.05, 0.2, size=(int(floaters.sum()), 1)) * radius_gt
    points[floaters] += mesh.face_normals[face[floaters]] * lift
    scales = nearest_neighbour_scale(points)[:, None] * rng.uniform(0.8, 1.3, size=(count, 2))
    surfels = dict(means=points, quats=frames_with_normal(torch.from_numpy(normals)).numpy(), scales=scales,
                   opacities=rng.uniform(0.6, 1.0, count))
    shift = rng.normal(size=3)
    alignment = (1.01, _rotation(degrees, seed), shift_rel * radius_gt * shift / np.linalg.norm(shift))
    return _case("final", surfels, Vg, Fg, alignment)


def run_case(run_dir: Path) -> dict:
    """The final surfels of a finished run, its scene's GT mesh and its poses' alignment."""
    import torch
    from omegaconf import OmegaConf
    from plyfile import PlyData

    from moomins.datamodules.readers import load_scene
    from moomins.eval.poses import pose_errors

    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    scene = load_scene(cfg.data)
    v = PlyData.read(str(run_dir / "canonical.ply"))["vertex"]
    quats = np.stack([v[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    surfels = dict(means=np.stack([v["x"], v["y"], v["z"]], 1), quats=quats / np.linalg.norm(quats, axis=1)[:, None],
                   scales=np.exp(np.stack([v["scale_0"], v["scale_1"]], 1)),
                   opacities=torch.sigmoid(torch.from_numpy(np.asarray(v["opacity"], np.float64))).numpy())
    poses = json.loads((run_dir / "poses.json").read_text())
    instances = json.loads((run_dir / "metrics.json").read_text())["instances"]
    use = [j for j, p in enumerate(poses) if not p["removed"] and instances[j]["gt_index"] is not None]
    R = np.array([np.reshape(poses[j]["cam_R_m2c"], (3, 3)) for j in use])
    t = np.array([poses[j]["cam_t_m2c"] for j in use])
    gt_index = [instances[j]["gt_index"] for j in use]
    errors = pose_errors(R, t, scene.gt_R[gt_index], scene.gt_t[gt_index], align="sim3")
    return _case("final", surfels, np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces), errors.alignment)


def far_case(case: dict, gt: str, degrees: float, shift_rel: float, seed: int) -> dict:
    """A case's surfels against another GT (scaled to its radius), ``shift_rel`` radii off."""
    V, F = _gt(gt)
    radius = float(np.linalg.norm(V - V.mean(0), axis=1).max())
    means = case["means"].astype(np.float64)
    s = radius / float(np.linalg.norm(means - means.mean(0), axis=1).max())
    shift = np.random.default_rng(seed).normal(size=3)
    return dict(case, gt_vertices=np.asarray(V, np.float64), gt_faces=np.asarray(F, np.int64), align_s=s,
                align_R=_rotation(degrees, seed), align_t=shift_rel * radius * shift / np.linalg.norm(shift)
                - s * means.mean(0))


def _case(stage: str, surfels: Any, V: np.ndarray, F: np.ndarray, alignment: tuple) -> dict:
    get = surfels.get if isinstance(surfels, dict) else lambda name: getattr(surfels, name).detach().numpy()
    s, R, t = alignment
    return dict(stage=stage, **{k: np.asarray(get(k), np.float32) for k in ("means", "quats", "scales", "opacities")},
                gt_vertices=np.asarray(V, np.float64), gt_faces=np.asarray(F, np.int64),
                align_s=float(s), align_R=np.asarray(R, np.float64), align_t=np.asarray(t, np.float64))


def builtin_cases() -> dict[str, Callable[[], dict]]:
    s, degrees, t = DEMO_INIT_ALIGNMENT

    def demo_init() -> dict:
        case = sphere_case("die", 16.355 / 20.0, 0.0, 0.0, 0)
        case.update(align_s=s, align_R=_rotation(degrees, 1), align_t=np.asarray(t))
        return case

    return {
        "demo-init": demo_init,
        "die640-init": lambda: sphere_case("die", 0.85, 3.0, 0.15, 2),
        "die640-final": lambda: surface_case("die", "die", 16500, 1.0, 0.03, 3),
        "metal-init": lambda: sphere_case("metal", 0.85, 3.0, 0.15, 4),
        "metal-final": lambda: surface_case("metal", "metal", 20000, 1.0, 0.03, 5),
        "bushing-init": lambda: sphere_case("bushing", 0.85, 5.0, 0.3, 6),
        "bushing-far": lambda: surface_case("bushing", "die", 20000, 10.0, 0.3, 7),
    }


# ----------------------------------------------------------------------------- worker

def _timed(times: dict[str, float], stage: str, function: Callable) -> Callable:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        started = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            times[stage] = times.get(stage, 0.0) + time.perf_counter() - started
    return wrapper


def worker(case_path: str, repeats: int) -> list[dict]:
    """Run ``MeshEvaluator`` on the case ``repeats`` times with the code on ``sys.path``."""
    import importlib
    from types import SimpleNamespace

    import torch
    import trimesh

    import moomins.eval.chamfer as chamfer
    from moomins.callbacks.mesh_eval import MeshEvaluator
    from moomins.configs.callbacks import MeshEvalConfig
    from moomins.rasterizers import get_rasterizer

    data = dict(np.load(case_path))
    surfels = SimpleNamespace(**{k: torch.from_numpy(data[k]) for k in ("means", "quats", "scales", "opacities")})
    system = SimpleNamespace(surfels=SimpleNamespace(activated=lambda: surfels), rasterize=get_rasterizer("cpu"))
    gt = trimesh.Trimesh(data["gt_vertices"], data["gt_faces"], process=False)
    alignment = (float(data["align_s"]), data["align_R"], data["align_t"])
    stage = str(data["stage"])
    times: dict[str, float] = {}
    for name, (module, function) in TIMED.items():
        mod = importlib.import_module(module)
        setattr(mod, function, _timed(times, name, getattr(mod, function)))
    results: list[Any] = []
    exact = chamfer.chamfer_distance

    def chamfer_call(*args: Any, **kwargs: Any) -> Any:
        started, icp_before = time.perf_counter(), times.get("icp", 0.0)
        result = exact(*args, **kwargs)
        spent = time.perf_counter() - started - (times.get("icp", 0.0) - icp_before)
        times["distances"] = times.get("distances", 0.0) + spent
        results.append(result)
        return result

    chamfer.chamfer_distance = chamfer_call
    rows = []
    with tempfile.TemporaryDirectory() as out_dir:
        evaluator = MeshEvaluator(out_dir, gt, MeshEvalConfig())
        for _ in range(repeats):
            times.clear()
            results.clear()
            started, cpu_started = time.perf_counter(), time.process_time()
            out = evaluator(system, stage, alignment)
            total, cpu = time.perf_counter() - started, time.process_time() - cpu_started
            times["other"] = total - sum(times.values())
            last = results[-1]
            rows.append(dict(seconds=dict(times), total=total, cpu=cpu, d_c=out.chamfer, vertices=out.vertices,
                             icp_iterations=results[0].icp_iterations, icp_scale=float(results[0].sim3[0]) / alignment[0],
                             icp_rejected=len(results) > 1, est_to_gt=last.est_to_gt, gt_to_est=last.gt_to_est))
    return rows


# ----------------------------------------------------------------------------- driver

def _run_worker(tree: Path, case_path: Path, repeats: int, timeout: float) -> list[dict] | None:
    env = dict(os.environ, PYTHONPATH=str(tree))
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", str(case_path), "--repeats", str(repeats)]
    try:
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout, check=True)
    except subprocess.TimeoutExpired:
        return None
    except subprocess.CalledProcessError as error:
        raise RuntimeError(f"worker failed for {case_path} in {tree}:\n{error.stderr[-3000:]}") from error
    return json.loads(done.stdout.strip().splitlines()[-1])


def _alternate(case_path: Path, old_tree: Path, args: argparse.Namespace) -> tuple[list | None, list | None]:
    """One run of the new code, one of the old, and again: the machine's load drifts, and
    alternating spreads the drift over both. A version that timed out is not run again."""
    new: list | None = []
    old: list | None = []
    for k in range(max(args.repeats, args.baseline_repeats or args.repeats)):
        if new is not None and k < args.repeats:
            rows = _run_worker(ROOT, case_path, 1, args.timeout)
            new = None if rows is None else new + rows
        if old is not None and k < (args.baseline_repeats or args.repeats):
            rows = _run_worker(old_tree, case_path, 1, args.baseline_timeout or args.timeout)
            old = None if rows is None else old + rows
    return new, old


def _median(rows: list[dict] | None, key: str) -> float:
    if not rows:
        return float("nan")
    return float(np.median([r[key] if key in ("total", "cpu") else r["seconds"].get(key, 0.0) for r in rows]))


def _table(results: dict[str, dict[str, Any]], timeouts: dict[str, float]) -> str:
    head = "| case | version | " + " | ".join(STAGES) + " | total | CPU | d_c | vertices | ICP it. |"
    lines = [head, "|" + "---|" * (len(STAGES) + 7)]
    for name, res in results.items():
        old, new = res["old"], res["new"]
        for label, rows in (("old", old), ("new", new)):
            if rows is None:
                lines.append(f"| {name} | {label} | " + " | ".join("" for _ in STAGES) + f" | > {timeouts[label]:.0f} | | | | |")
                continue
            cells = " | ".join(f"{_median(rows, s):.2f}" for s in STAGES)
            lines.append(f"| {name} | {label} | {cells} | {_median(rows, 'total'):.2f} | {_median(rows, 'cpu'):.2f} | "
                         f"{rows[0]['d_c']:.6g} | "
                         f"{rows[0]['vertices']} | {rows[0]['icp_iterations']} |")
        ratio = " | ".join(f"{_median(old, s) / max(_median(new, s), 1e-9):.1f}x" if old else "" for s in STAGES)
        total, cpu = ((_median(old, key) / _median(new, key) if old else float("nan")) for key in ("total", "cpu"))
        dc = (f"{new[0]['d_c'] / old[0]['d_c'] - 1:+.1e}" if old and old[0]["d_c"] and new[0]["d_c"] else "n/a")
        lines.append(f"| {name} | old/new | {ratio} | {total:.1f}x | {cpu:.1f}x | rel. {dc} | | |")
    return "\n".join(lines)


def _cpu_name() -> str:
    """The CPU model and its widest vector extension (absolute times depend on both)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine()
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), [])
    vector = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "SSE"
    return f"{name or platform.machine()} ({vector})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    # main before this branch's evaluation changes (same MeshEvaluator interface, old algorithms)
    parser.add_argument("--baseline", default="40e5cd9", help="git revision of the old code")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", default=None, help="comma-separated names (default: all, run cases included)")
    parser.add_argument("--baseline-repeats", type=int, default=None, help="runs of the old code (default: --repeats)")
    parser.add_argument("--run", action="append", default=[], help="a finished run directory (repeatable)")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per worker before it is stopped")
    parser.add_argument("--baseline-timeout", type=float, default=None, help="the same for the old code")
    parser.add_argument("--json", default=None)
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.repeats)))
        return
    sys.path.insert(0, str(ROOT))  # the driver builds the cases with this tree's code
    cases = builtin_cases()
    for directory in args.run:
        cases[f"run:{Path(directory).name}"] = lambda d=directory: run_case(Path(d))
        cases[f"run:{Path(directory).name}@bushing"] = lambda d=directory: far_case(run_case(Path(d)), "bushing",
                                                                                  10.0, 0.3, 8)
    if args.cases:
        cases = {name: cases[name] for name in args.cases.split(",")}
    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        old_tree = Path(tmp) / "baseline"
        old_tree.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline, "moomins"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(old_tree)], input=archive, check=True)
        for name, build in cases.items():
            case_path = Path(tmp) / f"{name.replace(':', '_')}.npz"
            np.savez(case_path, **build())
            new, old = _alternate(case_path, old_tree, args)
            results[name] = {"old": old, "new": new}
            print(f"{name}: old {_median(old, 'total'):.1f} s, new {_median(new, 'total'):.1f} s", file=sys.stderr)
    load = os.getloadavg()
    print(f"{_cpu_name()}, {os.cpu_count()} cores, load average "
          f"{load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; baseline {args.baseline}; median of {args.repeats} runs "
          f"(old: {args.baseline_repeats or args.repeats}), seconds\n")
    print(_table(results, {"new": args.timeout, "old": args.baseline_timeout or args.timeout}))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
