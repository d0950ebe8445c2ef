"""``python -m moomins.train``: compose the config, load the scene, optimise, write the run outputs.

Typical calls (DESIGN.md, "Contracts")::

    python -m moomins.train +experiment=demo
    python -m moomins.train data=bop data.scene_dir=DIR data.image_id=0 data.obj_id=1 \
        init=gt_noise init.rot_deg=5 init.trans=30 trainer.max_steps=3000 hydra.run.dir=OUT

With ``trainer.max_steps=0`` the command loads and validates everything, prints a one-screen
summary of the scene and exits 0. Problems a user can fix (a missing file, a bad option) end
with one ``error:`` line naming the file or option and exit code 2, never a traceback.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

# OpenMP threads that spin while waiting steal the cores that the rasterizer's own worker
# threads need (measured: steps up to 2x slower on 2 cores under load). Must precede torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra
from omegaconf import DictConfig, OmegaConf

from moomins.errors import ConfigError, MoominsError

log = logging.getLogger("moomins")


def validate_config(cfg: DictConfig) -> None:
    """Check the values that would otherwise fail deep inside a run."""
    from moomins.registry import RASTERIZERS, SCENE_READERS

    steps = cfg.trainer.max_steps
    if not isinstance(steps, int) or steps < 0:
        raise ConfigError(f"trainer.max_steps must be an integer >= 0, got {steps!r}")
    downscale = cfg.data.get("downscale", 1)
    if not isinstance(downscale, int) or downscale < 1:
        raise ConfigError(f"data.downscale must be an integer >= 1, got {downscale!r}")
    reader = cfg.data.get("reader")
    if reader not in SCENE_READERS:
        raise ConfigError(
            f"data.reader={reader!r} is not a scene reader; known: {', '.join(SCENE_READERS.names())}"
        )
    name = cfg.rasterizer.name
    if name != "auto" and name not in RASTERIZERS:
        raise ConfigError(
            f"rasterizer={name!r} is not a rasterizer; known: auto, {', '.join(RASTERIZERS.names())}"
        )
    missing = OmegaConf.missing_keys(cfg.data)
    if missing:
        keys = ", ".join(f"data.{k}" for k in sorted(missing))
        raise ConfigError(f"the {reader} reader needs {keys} (e.g. {sorted(missing)[0]}=...)")


def run(cfg: DictConfig) -> int:
    """Everything after composition; returns the exit code."""
    from moomins.datamodules.readers import load_scene

    validate_config(cfg)
    started = time.time()
    scene = load_scene(cfg.data)
    timings = {"loading": time.time() - started}
    print(scene.summary())
    if cfg.trainer.max_steps == 0:
        print("trainer.max_steps=0: scene and config are valid; nothing to optimise.")
        return 0
    from moomins.pipeline import train_scene

    reference = None
    segmenter = str(cfg.get("segmenter", {}).get("name", "gt"))
    if segmenter != "gt" or not scene.has_masks:
        from moomins.init.segmentation import segment

        # The scene as read (with its ground truth, when it has one) stays the reference that
        # the evaluation matches the new masks to (by IoU); the method sees only the new masks.
        reference = scene if scene.gt_R is not None else None
        started = time.time()
        scene, report = segment(scene, cfg.segmenter)
        timings["segmentation"] = time.time() - started
        log.info("segmenter=%s: %d instances (%.1f s)", report.get("name", segmenter), scene.J,
                 timings["segmentation"])
    out_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    train_scene(cfg, scene, out_dir, reference=reference, timings=timings)
    print(run_summary(out_dir))
    return 0


def run_summary(out_dir: Path) -> str:
    """The lines printed at the end of a run: errors before and after, and where the outputs are."""
    from moomins.report import read_run, table_row

    metrics = read_run(out_dir)
    row = table_row(out_dir.name, metrics)
    units = row["units"]

    def fmt(value: object, unit: str) -> str:
        return "n/a" if value is None else f"{value:.2f} {unit}"

    lines = [f"moomins: {row['steps']} steps in {row['time'] / 60:.1f} min "
             f"(rasterizer {metrics.get('rasterizer')}, {metrics.get('surfels')} surfels)"]
    for label, prefix in (("init ", "init "), ("final", "")):
        lines.append(f"  {label}: MRE {fmt(row[prefix + 'MRE'], 'deg')}, MTE {fmt(row[prefix + 'MTE'], units)}, "
                     f"d_c {fmt(row[prefix + 'd_c'], units)}")
    timings = metrics.get("timings") or {}
    if timings:
        lines.append("  stages : " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))
    written = [name for name in ("poses.json", "canonical.ply", "mesh.ply", "metrics.json", "renders/",
                                 "tensorboard/") if (out_dir / name.rstrip("/")).exists()]
    lines.append(f"  outputs: {out_dir.resolve()} ({', '.join(written)})")
    return "\n".join(lines)


# An absolute path: a relative one resolves only when this module runs as __main__, and the
# console script `moomins-train` imports it instead.
CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "conf")


@hydra.main(config_path=CONFIG_DIR, config_name="train", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> None:
    try:
        code = run(cfg)
    except MoominsError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(error.exit_code)
    sys.exit(code)


def main() -> None:
    """Console-script entry point (``moomins-train``)."""
    _hydra_main()


if __name__ == "__main__":
    main()
