"""Benchmark of the initialisers: ``sfm_plain`` (the paper's COLMAP step) against ``sfm``.

On generated die, box and metal scenes at 640x480 and 1280x960 (ground-truth masks, as the
paper's Table 2 initialisation is evaluated), per run: the fraction of instances whose initial
rotation is within 5 and 15 degrees of the truth after the evaluation's Sim(3) alignment over
ALL instances (guesses included), the median error, the instances registered by SfM and the
same errors aligned on those alone, and the wall / CPU time (2 shared cores: noisy). Scenes are generated once into the synthetic cache ($MOOMINS_CACHE or
~/.cache/moomins). Not part of the tests; run it with

    python benchmarks/init.py [--objects die,box,metal] [--sizes 640x480,1280x960] [--seeds 0]
                              [--methods sfm_plain,sfm] [--json out.json]

and paste the Markdown table it prints.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hydra import compose, initialize_config_dir  # noqa: E402

from moomins.datamodules.readers import load_scene  # noqa: E402
from moomins.datamodules.readers.synthetic import default_cache_dir, ensure_synthetic_scene  # noqa: E402
from moomins.registry import INITIALISERS  # noqa: E402
from moomins.train import CONFIG_DIR  # noqa: E402


def run_one(method: str, scene, seed: int) -> dict:
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"init={method}"]).init  # as `python -m moomins.train init=...`
    wall, cpu = time.time(), time.process_time()
    init = INITIALISERS.get(method)(scene, cfg, seed)
    wall, cpu = time.time() - wall, time.process_time() - cpu
    gt = init.report.get("gt", {})
    errors = np.asarray(gt.get("rot_deg") or [np.nan] * scene.J)
    return {"method": method, "instances": scene.J, "registered": init.report["registered"],
            "within_5": float(np.mean(errors < 5)), "within_15": float(np.mean(errors < 15)),
            "median_deg": float(np.median(errors)), "wall_s": wall, "cpu_s": cpu,
            "registered_median_deg": (gt.get("registered") or {}).get("median_deg"),
            "registered_within_15": (gt.get("registered") or {}).get("within_15"),
            "timings_s": init.report.get("timings_s"), "geometry": init.geometry}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--objects", default="die,box,metal")
    parser.add_argument("--sizes", default="640x480,1280x960")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--methods", default="sfm_plain,sfm")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = []
    for obj in args.objects.split(","):
        for size in args.sizes.split(","):
            width, height = (int(v) for v in size.split("x"))
            for seed in (int(s) for s in args.seeds.split(",")):
                scene_dir = ensure_synthetic_scene(obj, 0, width, height, seed, default_cache_dir(), {})
                scene = load_scene({"reader": "bop", "scene_dir": str(scene_dir), "image_id": 0, "obj_id": 1})
                for method in args.methods.split(","):
                    row = {"object": obj, "size": size, "seed": seed, **run_one(method, scene, seed)}
                    rows.append(row)
                    print(json.dumps({k: v for k, v in row.items() if k != "timings_s"}), file=sys.stderr)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {load:.1f}; "
          "rotation errors after Sim(3) over all instances; GT masks\n")
    print("| object | size | seed | method | J | registered | within 5° | within 15° | median ° "
          "| registered: within 15° / median ° | wall s | CPU s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")

    def pct(v: float | None) -> str:
        return "–" if v is None else f"{100 * v:.0f} %"

    def deg(v: float | None) -> str:
        return "–" if v is None else f"{v:.1f}"

    for r in rows:
        print(f"| {r['object']} | {r['size']} | {r['seed']} | {r['method']} | {r['instances']} | {r['registered']} | "
              f"{pct(r['within_5'])} | {pct(r['within_15'])} | {deg(r['median_deg'])} | "
              f"{pct(r['registered_within_15'])} / {deg(r['registered_median_deg'])} | "
              f"{r['wall_s']:.1f} | {r['cpu_s']:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
