"""Benchmark of the initialisers: ``sfm_plain`` (the paper's COLMAP step) against ``sfm``.

On generated die, box and metal scenes (ground-truth masks, as the paper's Table 2
initialisation is evaluated), or on BOP scene folders given with ``--scenes`` (e.g. the sets
of ``python -m moomins.synth.sets``), per run: the fraction of instances whose initial
rotation is within 5 and 15 degrees of the truth after the evaluation's Sim(3) alignment over
ALL instances (guesses included: the denominator is every GT instance), the median error, the
instances registered and the path that registered each (COLMAP's mapping or PnP, ``sfm``;
the homography path, ``planar``; a flagged best guess, ``guess``), the errors aligned on the
registered instances alone, and the wall / CPU time (2 shared cores: noisy). The ground truth
is read only after the initialiser has returned. Generated scenes go once into the synthetic
cache ($MOOMINS_CACHE or ~/.cache/moomins). Not part of the tests; run it with

    python benchmarks/init.py [--objects die,box,metal] [--sizes 640x480] [--seeds 0,1,2]
                              [--methods sfm_plain,sfm] [--json out.json]
    python benchmarks/init.py --scenes /work/scenes/box/dev /work/scenes/die40/dev/00_* \\
                              --methods sfm_noplanar,sfm_planar

(a folder holding scene folders counts as all of them) and paste the Markdown table it prints.
Methods: an initialiser's name, or ``sfm_planar`` / ``sfm_noplanar`` (``init=sfm`` with the
planar path forced on / off).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hydra import compose, initialize_config_dir  # noqa: E402

from moomins.datamodules.readers import load_scene  # noqa: E402
from moomins.datamodules.readers.synthetic import default_cache_dir, ensure_synthetic_scene  # noqa: E402
from moomins.registry import INITIALISERS  # noqa: E402
from moomins.train import CONFIG_DIR  # noqa: E402

# Benchmark method → (initialiser, command-line overrides of its config).
VARIANTS = {
    "sfm_planar": ("sfm", ["init.planar.enabled=true"]),
    "sfm_noplanar": ("sfm", ["init.planar.enabled=false"]),
}


def path_of(how: str) -> str:
    """The path that gave an instance its pose, from the report's ``status[].how``."""
    if how.startswith("guess"):
        return "guess"
    return "planar" if how.startswith("planar") else "sfm"


def run_one(method: str, scene, seed: int) -> dict:
    name, overrides = VARIANTS.get(method, (method, []))
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        # as `python -m moomins.train init=... init.key=value`
        cfg = compose("train", overrides=[f"init={name}", *overrides]).init
    wall, cpu = time.time(), time.process_time()
    init = INITIALISERS.get(name)(scene, cfg, seed)
    wall, cpu = time.time() - wall, time.process_time() - cpu
    gt = init.report.get("gt", {})
    errors = np.asarray(gt.get("rot_deg") or [np.nan] * scene.J)
    paths = Counter(path_of(s["how"]) for s in init.report["status"])
    return {"method": method, "instances": scene.J, "registered": init.report["registered"],
            "within_5": float(np.mean(errors < 5)), "within_15": float(np.mean(errors < 15)),
            "median_deg": float(np.median(errors)), "wall_s": wall, "cpu_s": cpu,
            "paths": dict(paths), "rot_deg": errors.tolist(),
            "registered_median_deg": (gt.get("registered") or {}).get("median_deg"),
            "registered_within_15": (gt.get("registered") or {}).get("within_15"),
            "timings_s": init.report.get("timings_s"), "geometry": init.geometry}


def scene_folders(paths: list[str]) -> list[Path]:
    """Every BOP scene folder named, a folder of scene folders standing for all of them."""
    out = []
    for p in map(Path, paths):
        if (p / "scene_gt.json").is_file() or (p / "scene_camera.json").is_file():
            out.append(p)
        else:
            inner = sorted(q for q in p.iterdir() if (q / "scene_camera.json").is_file())
            if not inner:
                raise SystemExit(f"error: {p} is neither a BOP scene folder nor a folder of them")
            out.extend(inner)
    return out


def scenes_to_run(args: argparse.Namespace) -> list[tuple[dict, Path]]:
    """(row labels, scene folder) of every scene to benchmark."""
    if args.scenes:
        return [({"scene": "/".join(p.parts[-3:]), "seed": 0}, p) for p in scene_folders(args.scenes)]
    out = []
    for obj in args.objects.split(","):
        for size in args.sizes.split(","):
            width, height = (int(v) for v in size.split("x"))
            for seed in (int(s) for s in args.seeds.split(",")):
                folder = ensure_synthetic_scene(obj, 0, width, height, seed, default_cache_dir(), {})
                out.append(({"scene": f"{obj} {size} seed {seed}", "seed": seed}, folder))
    return out


def print_table(rows: list[dict]) -> None:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {load:.1f}; "
          "rotation errors after Sim(3) over all GT instances; GT masks\n")
    print("| scene | method | J | registered | path sfm / planar / guess | within 5° | within 15° "
          "| median ° | registered: within 15° / median ° | wall s | CPU s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")

    def pct(v: float | None) -> str:
        return "–" if v is None else f"{100 * v:.0f} %"

    def deg(v: float | None) -> str:
        return "–" if v is None else f"{v:.1f}"

    for r in rows:
        p = r["paths"]
        print(f"| {r['scene']} | {r['method']} | {r['instances']} | {r['registered']} | "
              f"{p.get('sfm', 0)} / {p.get('planar', 0)} / {p.get('guess', 0)} | "
              f"{pct(r['within_5'])} | {pct(r['within_15'])} | {deg(r['median_deg'])} | "
              f"{pct(r['registered_within_15'])} / {deg(r['registered_median_deg'])} | "
              f"{r['wall_s']:.1f} | {r['cpu_s']:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--objects", default="die,box,metal")
    parser.add_argument("--sizes", default="640x480")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--scenes", nargs="+", default=None,
                        help="BOP scene folders (or folders of them) instead of generated scenes")
    parser.add_argument("--methods", default="sfm_plain,sfm")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = []
    for labels, folder in scenes_to_run(args):
        scene = load_scene({"reader": "bop", "scene_dir": str(folder), "image_id": 0, "obj_id": 1})
        for method in args.methods.split(","):
            row = {**labels, **run_one(method, scene, labels["seed"])}
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k not in ("timings_s", "rot_deg")}),
                  file=sys.stderr)
    print_table(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
