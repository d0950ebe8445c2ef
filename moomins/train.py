"""``python -m moomins.train``: compose the config, load the scene, optimise, write the run outputs.

Typical calls (more in the README)::

    python -m moomins.train +experiment=demo
    python -m moomins.train data=bop data.scene_dir=DIR data.image_id=0 data.obj_id=1 \
        init=gt_noise init.rot_deg=5 init.trans=30 hydra.run.dir=OUT

With ``trainer.max_steps=0`` the command loads and validates everything, prints a one-screen
summary of the scene and exits 0. Problems a user can fix (a missing file, a bad option) end
with one ``error:`` line naming the file or option and exit code 2, never a traceback. A value
of the wrong type fails earlier, when Hydra composes the config (its message names the key).

A multirun (``-m``) runs every job: a job that fails prints its ``error:`` line and the next one
starts; at the end the command lists the failed jobs and exits non-zero.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

# OpenMP threads that spin while waiting steal the cores that the rasterizer's own worker
# threads need (measured: steps up to 2x slower on 2 cores under load). Must precede torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from moomins.configs.store import register_schemas
from moomins.errors import MoominsError
from moomins.validation import check_command_line, validate_config, validate_run

log = logging.getLogger("moomins")
# The YAML files name their schemas (``defaults: [base_model, _self_]``): they must be in
# Hydra's ConfigStore before anything composes conf/ (this run, the tests, other entry points).
register_schemas()


def run(cfg: DictConfig) -> int:
    """Everything after composition; returns the exit code."""
    from moomins.datamodules.readers import load_scene
    from moomins.run_folder import append_to_log, prepare_run

    hydra_cfg = HydraConfig.get()
    overridden = [arg.split("=", 1)[0].lstrip("+~") for arg in hydra_cfg.overrides.task]
    cfg = prepare_run(cfg, Path(hydra_cfg.runtime.output_dir), overridden)
    if cfg is None:  # resume= of a finished run
        return 0
    validate_config(cfg)
    started = time.time()
    scene = load_scene(cfg.data)
    timings = {"loading": time.time() - started}
    validate_run(cfg, scene)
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
        try:
            scene, report = segment(scene, cfg.segmenter)
        except BaseException as error:  # long work failed: the run folder's log says so too
            append_to_log(Path(hydra_cfg.runtime.output_dir), f"run failed in segmentation: {error}")
            raise
        timings["segmentation"] = time.time() - started
        log.info("segmenter=%s: %d instances (%.1f s)", report.get("name", segmenter), scene.J,
                 timings["segmentation"])
    out_dir = Path(HydraConfig.get().runtime.output_dir)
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
    if metrics.get("ground_truth") is False:
        lines.append("  no ground truth: poses and mesh only")
    else:
        for label, prefix in (("init ", "init "), ("final", "")):
            lines.append(f"  {label}: MRE {fmt(row[prefix + 'MRE'], 'deg')}, MTE {fmt(row[prefix + 'MTE'], units)}, "
                         f"d_c {fmt(row[prefix + 'd_c'], units)}")
    timings = metrics.get("timings") or {}
    if timings:
        lines.append("  stages : " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))
    written = [name for name in ("poses.json", "results_bop.csv", "canonical.ply", "mesh_init.ply", "mesh.ply",
                                 "metrics.json", "status.json", "checkpoints/", "renders/", "tensorboard/")
               if (out_dir / name.rstrip("/")).exists()]
    lines.append(f"  outputs: {out_dir.resolve()} ({', '.join(written)})")
    return "\n".join(lines)


# An absolute path: a relative one resolves only when this module runs as __main__, and the
# console script `moomins-train` imports it instead.
CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "conf")


@dataclass
class JobOutcome:
    """How one run (one job of a multirun) ended."""

    label: str  # "#N (overrides)" for a multirun job
    code: int  # its exit code
    multirun: bool
    num: int = 0  # the job's number in its multirun


# The folder where every job leaves its outcome (set by main()): the joblib and submitit
# launchers run jobs in other processes, even on other machines, whose return values never reach
# main(). It lies in the working folder, which a SLURM sweep shares with its jobs already (the
# sweep's relative output folders resolve there).
OUTCOMES_ENV = "MOOMINS_JOB_OUTCOMES"


@hydra.main(config_path=CONFIG_DIR, config_name="train", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> int:
    """Hydra's task function: one run. It returns its exit code and never exits the process, so
    that a multirun goes on with the next job after a failed one."""
    try:
        code = run(cfg)
    except MoominsError as error:
        print(f"error: {error}", file=sys.stderr)
        code = error.exit_code
    hydra_cfg = HydraConfig.get()
    multirun = hydra_cfg.mode == RunMode.MULTIRUN
    label = f"#{hydra_cfg.job.num} ({' '.join(hydra_cfg.overrides.task)})" if multirun else "the run"
    folder = os.environ.get(OUTCOMES_ENV)
    if folder and Path(folder).is_dir():
        outcome = JobOutcome(label, code, multirun, int(hydra_cfg.job.num) if multirun else 0)
        (Path(folder) / f"{outcome.num}.json").write_text(json.dumps(asdict(outcome)))  # a requeued job overwrites
    return code


def exit_code(outcomes: list[JobOutcome]) -> int:
    """The command's exit code; a multirun with failed jobs lists them on stderr."""
    failed = [o for o in outcomes if o.code != 0]
    if failed and any(o.multirun for o in outcomes):
        print(f"error: {len(failed)} of {len(outcomes)} jobs failed: {'; '.join(o.label for o in failed)}",
              file=sys.stderr)
    return max((o.code for o in failed), default=0)


def _outcomes_folder() -> Path:
    try:
        return Path(tempfile.mkdtemp(prefix=".moomins-jobs-", dir=os.getcwd()))
    except OSError:  # a working folder we may not write: then only jobs on this machine report
        return Path(tempfile.mkdtemp(prefix="moomins-jobs-"))


def main() -> None:
    """Console-script entry point (``moomins-train``)."""
    from moomins.run_folder import prepare_command_line

    try:
        # what Hydra itself would refuse with a traceback, or a message without the fix; then a
        # named run folder that holds a run, refused before Hydra writes there
        check_command_line(sys.argv[1:])
        sys.argv[1:] = prepare_command_line(sys.argv[1:])
    except MoominsError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(error.exit_code)
    folder = _outcomes_folder()
    os.environ[OUTCOMES_ENV] = str(folder)
    try:
        _hydra_main()
        outcomes = [JobOutcome(**json.loads(p.read_text())) for p in folder.glob("*.json")]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    sys.exit(exit_code(sorted(outcomes, key=lambda o: o.num)))


if __name__ == "__main__":
    main()
