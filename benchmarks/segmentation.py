"""Benchmark of ``segmenter=classical`` against the ground-truth visible masks of BOP scenes.

Per scene: the GT instances, the masks found, those matched (IoU >= 0.5 in the one-to-one
assignment of highest summed IoU), the mean IoU over ALL GT instances (an unmatched one counts
0), the unmatched masks (fragments or false positives) and the seconds the segmenter took
(2 shared cores: noisy). Scenes are either BOP scene folders (``--scenes``) or scenes of the
generator's named sets (``--sets``, see ``python -m moomins.synth.sets``), rendered into
``--root`` unless a folder there already holds them (default: the synthetic cache,
$MOOMINS_CACHE/synthetic/sets or ~/.cache/moomins/synthetic/sets). Not part of the tests; run
it with

    python benchmarks/segmentation.py [--sets metal/dev die40/dev/0 ...] [--root DIR]
                                      [--scenes DIR ...] [--segmenter KEY=VALUE ...] [--json out.json]

and paste the Markdown table it prints. ``--segmenter threshold=5`` overrides an option of
``ClassicalOptions`` as ``segmenter.threshold=5`` would.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from moomins.datamodules.readers import load_scene  # noqa: E402
from moomins.datamodules.readers.synthetic import default_cache_dir  # noqa: E402
from moomins.errors import ConfigError, run_command  # noqa: E402
from moomins.eval.segmentation import segmentation_scores  # noqa: E402
from moomins.init.segmentation.classical import ClassicalOptions, segment_classical  # noqa: E402
from moomins.synth import sets  # noqa: E402


def scene_folders(set_names: list[str], root: Path) -> list[tuple[str, Path]]:
    """(name, folder) of every scene of the sets or single scenes named, rendered if missing."""
    out = []
    for name in set_names:
        items = [sets.scene(name)] if name.count("/") == 2 else sets.scenes(name)
        for sc in items:
            folder, seconds = sets.ensure(sc, root)
            if seconds is not None:
                print(f"rendered {sc.name} in {seconds:.0f} s", file=sys.stderr)
            out.append((sc.name, folder))
    return out


def run_one(name: str, folder: Path, options: ClassicalOptions) -> dict:
    scene = load_scene({"reader": "bop", "scene_dir": str(folder), "image_id": 0, "obj_id": 1})
    t0 = time.perf_counter()
    result = segment_classical(scene.image, options)
    seconds = time.perf_counter() - t0
    scores = segmentation_scores(result.masks, scene.visible_masks)
    return {"scene": name, **{k: v for k, v in scores.items() if k != "iou"},
            "iou": [round(float(v), 4) for v in scores["iou"]], "split": result.report["split"],
            "fragments": len(result.report["fragments"]), "seconds": seconds}


def _options(pairs: list[str]) -> ClassicalOptions:
    cfg = {"name": "classical"}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ConfigError(f"--segmenter takes KEY=VALUE, got {pair!r}")
        cfg[key] = yaml.safe_load(value)
    return ClassicalOptions.from_config(cfg)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="*", default=None,
                        help="set names (metal/dev) or scenes (metal/dev/0); default: metal/dev/0 die40/dev/0")
    parser.add_argument("--root", default=None, help="where set scenes are rendered or found")
    parser.add_argument("--scenes", nargs="*", default=[], help="BOP scene folders")
    parser.add_argument("--segmenter", nargs="*", default=[],
                        help="KEY=VALUE options of segmenter=classical")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    options = _options(args.segmenter)
    root = Path(args.root) if args.root else default_cache_dir() / "sets"
    names = args.sets if args.sets is not None else ([] if args.scenes else ["metal/dev/0", "die40/dev/0"])
    folders = scene_folders(names, root) + [(str(Path(s)), Path(s)) for s in args.scenes]
    rows = []
    for name, folder in folders:
        rows.append(run_one(name, folder, options))
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "iou"}), file=sys.stderr)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {load:.1f}; "
          "segmenter=classical; matched: IoU >= 0.5 one-to-one; mean IoU over all GT instances\n")
    print("| scene | GT | found | matched | mean IoU | unmatched (fragments / false pos.) | split | s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['gt']} | {r['found']} | {r['matched']} | {r['mean_iou']:.3f} | "
              f"{r['unmatched']} | {r['split']} | {r['seconds']:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
