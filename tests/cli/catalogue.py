"""The catalogue of malformed command lines (issue 14): each case, what its message must say, and
how they run.

Every case is a real ``python -m moomins.train`` command line. The cases run in two groups, one
interpreter each, through ``tests/datamodules/readers/cli_driver.py`` (``runpy`` executes exactly
what ``python -m`` runs: argv, Hydra, the entry point's error handling, ``sys.exit``), the two
groups side by side; a case that needs its own environment runs as its own process.

    python tests/cli/catalogue.py --print     # run every case, print the table (case, command, message)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DRIVER = REPO / "tests" / "datamodules" / "readers" / "cli_driver.py"
# Validation only: every case stops at the pass that trainer.max_steps=0 runs.
BASE = ("data=bop", "data.scene_dir={bop}", "trainer.max_steps=0")


@dataclass(frozen=True)
class Case:
    """One command line; ``says``: substrings of its message (the option or file, and the fix)."""

    name: str
    argv: tuple[str, ...]
    says: tuple[str, ...]
    base: bool = True  # prepend BASE (the tiny BOP scene, validation only)
    hydra: bool = False  # refused by Hydra while composing: its own message, exit 1
    env: dict[str, str] = field(default_factory=dict)  # run alone, with these variables
    needs_no_cuda: bool = False  # about what this machine lacks

    def command(self) -> list[str]:
        return [*(BASE if self.base else ()), *self.argv]


def _case(name: str, *argv: str, says: tuple[str, ...], **options: object) -> Case:
    return Case(name, argv, says, **options)  # type: ignore[arg-type]


CASES: tuple[Case, ...] = (
    # ---- composed by Hydra: its message names the override and what it expects
    _case("seed_not_a_number", "seed=abc", says=("seed=abc", "Integer"), hydra=True),
    _case("steps_not_a_number", "trainer.max_steps=abc", says=("trainer.max_steps=abc", "Integer"), hydra=True),
    _case("lr_not_a_number", "model.lr.means=abc", says=("model.lr.means=abc", "Float"), hydra=True),
    _case("unknown_rasterizer_option", "rasterizer=nope", says=("rasterizer/nope", "Available options"), hydra=True),
    _case("unknown_init_option", "init=nope", says=("init/nope", "Available options", "sfm"), hydra=True),
    _case("unknown_key_without_plus", "model.lr.means_typo=1",
          says=("model.lr.means_typo", "+model.lr.means_typo=1"), hydra=True),
    # ---- the command line itself, before Hydra starts
    _case("checkpoint_name_with_equals", "ckpt_path={tmp}/epoch=0-step=10.ckpt",
          says=("ckpt_path=", "unquoted '='", "fix: quote the value")),
    _case("run_dir_is_a_file", "hydra.run.dir={file}", says=("hydra.run.dir=", "is a file", "fix: hydra.run.dir=")),
    _case("run_dir_inside_a_file", "hydra.run.dir={file}/run", says=("hydra.run.dir=", "is a file", "fix:")),
    _case("run_dir_read_only", "hydra.run.dir={readonly}/run",
          says=("hydra.run.dir=", "cannot write", "fix: hydra.run.dir= a folder you can write")),
    _case("sweep_dir_is_a_file", "-m", "seed=0,1", "hydra.sweep.dir={file}",
          says=("hydra.sweep.dir=", "is a file", "fix: hydra.sweep.dir=")),
    # ---- unknown keys, also force-added ones
    _case("unknown_lr_key", "+model.lr.means_typo=1", says=("model.lr.means_typo", "known keys of model.lr")),
    _case("unknown_init_key", "+init.rot_degs=20", says=("init.rot_degs", "known keys of init", "rot_deg")),
    _case("unknown_trainer_key", "+trainer.precision=16", says=("trainer.precision", "known keys of trainer")),
    _case("unknown_data_key", "+data.foo=1", says=("data.foo", "known keys of data", "scene_dir")),
    # ---- numbers: types and ranges
    _case("seed_negative", "seed=-1", says=("seed must be an integer in [0, 4294967295], got -1", "fix: seed=0")),
    _case("seed_too_large", "seed=5000000000", says=("seed must be", "fix: seed=0")),
    _case("steps_negative", "trainer.max_steps=-3", says=("trainer.max_steps must be an integer >= 0",
                                                          "fix: trainer.max_steps=1500")),
    _case("time_budget_zero", "trainer.time_budget_s=0", says=("trainer.time_budget_s must be a number > 0, got 0",)),
    _case("surfel_count_zero", "model.surfels.count=0", says=("model.surfels.count must be an integer >= 1",
                                                              "fix: model.surfels.count=2000")),
    _case("rotation_nan", "init.rot_deg=nan", says=("init.rot_deg must be a finite number, got nan",
                                                    "fix: init.rot_deg=5.0")),
    _case("rotation_inf", "init.rot_deg=inf", says=("init.rot_deg must be a finite number", "fix: init.rot_deg=")),
    _case("rotation_negative", "init.rot_deg=-5", says=("init.rot_deg must be a number in [0, 180]", "fix:")),
    _case("rotation_over_180", "init.rot_deg=270", says=("init.rot_deg must be a number in [0, 180]", "fix:")),
    _case("translation_negative", "init.trans=-1", says=("init.trans must be a number >= 0", "fix: init.trans=30.0")),
    _case("translation_nan", "init.trans=nan", says=("init.trans must be a finite number", "fix: init.trans=")),
    _case("relative_translation_negative", "init.trans_rel=-0.1", says=("init.trans_rel must be", "fix:")),
    _case("lr_negative", "model.lr.means=-1", says=("model.lr.means must be a number >= 0", "fix: model.lr.means=")),
    _case("lr_infinite", "model.lr.pose_rotation=inf", says=("model.lr.pose_rotation must be a finite number",
                                                             "fix: model.lr.pose_rotation=")),
    _case("instance_dropout_over_1", "model.instance_dropout=1.5",
          says=("model.instance_dropout must be a number in [0, 1]", "fix: model.instance_dropout=0.6")),
    _case("gaussian_dropout_negative", "model.gaussian_dropout=-0.1",
          says=("model.gaussian_dropout must be a number in [0, 1]", "fix: model.gaussian_dropout=0.3")),
    _case("fraction_over_1", "model.coarse_to_fine.until_fraction=2",
          says=("model.coarse_to_fine.until_fraction must be a number in [0, 1]", "fix:")),
    _case("opacity_zero", "model.surfels.opacity=0", says=("model.surfels.opacity must be a number in (0, 1]",
                                                           "fix: model.surfels.opacity=0.1")),
    _case("ssim_weight_over_1", "model.loss.lambda_ssim=2", says=("model.loss.lambda_ssim must be", "fix:")),
    _case("loss_weight_negative", "model.loss.weights.mask=-1", says=("model.loss.weights.mask must be", "fix:")),
    _case("densify_every_zero", "callbacks.adc.densify_every=0",
          says=("callbacks.adc.densify_every must be an integer >= 1", "fix: callbacks.adc.densify_every=100")),
    _case("removal_fraction_over_1", "callbacks.instance_removal.at_fractions=[0.5,1.5]",
          says=("callbacks.instance_removal.at_fractions must be a number in [0, 1], got 1.5",
                "fix: callbacks.instance_removal.at_fractions=[0.5,0.7,0.9]")),
    _case("log_every_zero", "trainer.log_every_n_steps=0", says=("trainer.log_every_n_steps must be", "fix:")),
    _case("downscale_zero", "data.downscale=0", says=("data.downscale must be an integer >= 1", "fix: data.downscale=1")),
    _case("visible_fraction_over_1", "data.visib_fract_min=2", says=("data.visib_fract_min must be", "fix:")),
    _case("radius_negative", "init.radius=-1", says=("init.radius must be an integer > 0, got -1", "fix:")),
    # ---- strings with a closed set of values
    _case("background_unknown", "model.background=green",
          says=("model.background=green is not one of random, black, white", "fix: model.background=random")),
    _case("albedo_init_unknown", "model.surfels.albedo_init=paint", says=("model.surfels.albedo_init=paint", "fix:")),
    _case("geometry_unknown", "model.surfels.geometry=cube", says=("model.surfels.geometry=cube", "fix:")),
    _case("adc_mode_unknown", "callbacks.adc.mode=fast", says=("callbacks.adc.mode=fast", "fix: callbacks.adc.mode=")),
    _case("mesh_stage_unknown", "callbacks.mesh_eval.stages=[init,middle]",
          says=("callbacks.mesh_eval.stages=middle", "fix: callbacks.mesh_eval.stages=[init,final]")),
    _case("schedule_scale_word", "model.schedule_scale=fast", says=("model.schedule_scale=fast", "fix:")),
    _case("radius_word", "init.radius=huge", says=("init.radius=huge is not one of diameter, silhouette", "fix:")),
    # ---- registered names
    _case("segmenter_unknown", "segmenter.name=nope", says=("segmenter.name=nope", "fix: segmenter=NAME", "classical")),
    _case("initialiser_unknown", "init.name=nope", says=("init.name=nope", "fix: init=NAME", "sfm")),
    _case("rasterizer_name_unknown", "rasterizer.name=nope", says=("rasterizer=nope", "fix: rasterizer=NAME", "torch")),
    # ---- what this machine can run
    _case("accelerator_gpu_without_cuda", "trainer.accelerator=gpu", needs_no_cuda=True,
          says=("trainer.accelerator=gpu", "fix: trainer.accelerator=cpu")),
    _case("accelerator_cuda_without_cuda", "trainer.accelerator=cuda", needs_no_cuda=True,
          says=("trainer.accelerator=cuda", "fix: trainer.accelerator=cpu")),
    _case("accelerator_unknown", "trainer.accelerator=quantum",
          says=("trainer.accelerator=quantum is not an accelerator", "fix: trainer.accelerator=")),
    _case("gsplat_without_cuda", "rasterizer=gsplat", needs_no_cuda=True,
          says=("rasterizer=gsplat cannot run here", "fix: rasterizer=cpu or rasterizer=torch")),
    _case("cpu_backend_not_built", "rasterizer=cpu", env={"MOOMINS_CXX": "/nonexistent/g++", "MOOMINS_CACHE_DIR": "{tmp}/no_cache"},
          says=("rasterizer=cpu cannot run here", "fix: rasterizer=torch")),
    # ---- the scene
    _case("scene_dir_missing", "data=bop", "trainer.max_steps=0", base=False,
          says=("the bop reader needs data.scene_dir;", "fix: set it on the command line (data.scene_dir=...)")),
    _case("scene_dir_not_a_folder", "data.scene_dir={tmp}/nope", says=("{tmp}/nope", "data.scene_dir")),
    _case("object_not_in_scene", "data.obj_id=9", says=("9", "data.obj_id")),
    _case("gt_noise_without_gt", "data=folder", "data.dir={photo}", "trainer.max_steps=0", base=False,
          says=("init=gt_noise", "has none", "fix: init=sfm")),
    _case("gt_masks_without_masks", "data=folder", "data.dir={nomasks}", "init=sfm", "trainer.max_steps=0",
          base=False, says=("segmenter=gt", "has none", "segmenter=classical")),
    # ---- the checkpoint
    _case("checkpoint_missing", "ckpt_path={tmp}/nope.ckpt", says=("ckpt_path=", "no such file", "fix: pass a .ckpt")),
    _case("checkpoint_is_a_folder", "ckpt_path={tmp}", says=("ckpt_path=", "a folder", "fix: pass a .ckpt")),
    _case("checkpoint_truncated", "ckpt_path={truncated}",
          says=("ckpt_path=", "cannot be read as a checkpoint", "truncated", "fix: pass a .ckpt")),
    _case("checkpoint_not_torch", "ckpt_path={file}", says=("ckpt_path=", "cannot be read as a checkpoint", "fix:")),
    _case("checkpoint_of_another_scene", "ckpt_path={ckpt3}",
          says=("ckpt_path=", "is not of this scene", "3 instances in the checkpoint, 4 in the scene", "fix:")),
    _case("checkpoint_at_max_steps", "data=bop", "data.scene_dir={bop3}", "ckpt_path={ckpt3}", "trainer.max_steps=1",
          base=False, says=("ckpt_path=", "is at step 1", "fix: trainer.max_steps above 1", "resume=RUN_DIR")),
)


@dataclass
class Fixtures:
    """The files the cases name, made once (``{name}`` in a case's argv)."""

    values: dict[str, str]

    def fill(self, text: str) -> str:
        return text.format(**self.values)


def make_fixtures(root: Path) -> Fixtures:
    """Tiny scenes (4- and 3-instance BOP scenes, photo folders with and without masks), a real
    checkpoint of the 3-instance scene and a truncated copy, a file and a read-only folder."""
    from tests.data.fixtures import default_poses, write_bop_scene, write_photo_folder

    bop = write_bop_scene(root / "bop4").scene_dir
    bop3 = write_bop_scene(root / "bop3", poses=default_poses(3)).scene_dir
    photo = write_photo_folder(root / "photo")["dir"]
    nomasks = write_photo_folder(root / "nomasks", masks="none")["dir"]
    file = root / "a_file.txt"
    file.write_text("not a folder, not a checkpoint\n")
    ckpt = train_checkpoint(bop3, root / "ckpt_run")
    truncated = root / "truncated.ckpt"
    truncated.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    return Fixtures({"bop": str(bop), "bop3": str(bop3), "photo": str(photo), "nomasks": str(nomasks),
                     "file": str(file), "ckpt3": str(ckpt), "truncated": str(truncated), "tmp": str(root),
                     "readonly": str(readonly_folder(root))})


def readonly_folder(root: Path) -> Path:
    """A folder this process cannot write in: a chmod 555 one, or /sys for root (whom modes do not stop)."""
    if os.geteuid() == 0:
        return Path("/sys")
    folder = root / "readonly"
    folder.mkdir(exist_ok=True)
    folder.chmod(0o555)
    return folder


def train_checkpoint(scene_dir: Path, run: Path) -> Path:
    """A real checkpoint: one step on ``scene_dir`` (the final checkpoint Lightning writes)."""
    result = subprocess.run(
        [sys.executable, "-m", "moomins.train", "data=bop", f"data.scene_dir={scene_dir}", "trainer.max_steps=1",
         "model.surfels.count=50", "rasterizer=torch", "trainer.enable_progress_bar=false",
         "callbacks.mesh_eval.enabled=false", "callbacks.image_logging.enabled=false", f"hydra.run.dir={run}"],
        cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    plain = run / "one_step.ckpt"  # outside the run folder's own checkpoints/, which a run rewrites
    (run / "checkpoints" / "last.ckpt").rename(plain)
    return plain


@dataclass
class Outcome:
    code: int
    stderr: str


def run_catalogue(fixtures: Fixtures, work: Path, cases: tuple[Case, ...] = CASES) -> dict[str, Outcome]:
    """Every case's exit code and stderr: two driver groups side by side, env cases alone."""
    plain = [c for c in cases if not c.env]
    groups = [plain[0::2], plain[1::2]]
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(_run_group, group, fixtures, work, k) for k, group in enumerate(groups)]
        futures += [pool.submit(_run_alone, case, fixtures, work) for case in cases if case.env]
        outcomes: dict[str, Outcome] = {}
        for future in futures:
            outcomes.update(future.result())
    return outcomes


def _argv(case: Case, fixtures: Fixtures, work: Path) -> list[str]:
    argv = [fixtures.fill(arg) for arg in case.command()]
    if not any(arg.startswith(("hydra.run.dir=", "hydra.sweep.dir=")) for arg in argv):
        argv.append(f"hydra.run.dir={work / case.name}")
    return argv


def _run_group(group: list[Case], fixtures: Fixtures, work: Path, index: int) -> dict[str, Outcome]:
    jobs, results = work / f"jobs_{index}.json", work / f"results_{index}.json"
    jobs.write_text(json.dumps([{"name": c.name, "argv": _argv(c, fixtures, work)} for c in group]))
    subprocess.run([sys.executable, str(DRIVER), str(jobs), str(results)], cwd=REPO, env=_env(), check=True,
                   timeout=600)
    return {name: Outcome(r["code"], r["stderr"]) for name, r in json.loads(results.read_text()).items()}


def _run_alone(case: Case, fixtures: Fixtures, work: Path) -> dict[str, Outcome]:
    env = {**_env(), **{k: fixtures.fill(v) for k, v in case.env.items()}}
    result = subprocess.run([sys.executable, "-m", "moomins.train", *_argv(case, fixtures, work)], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=600)
    return {case.name: Outcome(result.returncode, result.stderr)}


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "0"}


def message(outcome: Outcome, case: Case) -> str:
    """The case's message: its ``error:`` line, or Hydra's lines joined."""
    lines = [line for line in outcome.stderr.splitlines() if line.strip()]
    if case.hydra:  # up to the config search path, which names no option
        shown = lines[:next((k for k, line in enumerate(lines) if line.startswith("Config search path")), None)]
        return " / ".join(line.strip() for line in shown if not line.startswith("Set the environment"))
    return next((line for line in lines if line.startswith("error:")), "")


def print_table(outcomes: dict[str, Outcome], fixtures: Fixtures) -> None:
    """The catalogue as a Markdown table: case, command, exit code, message (fixture paths as {names})."""
    def shorten(text: str) -> str:
        for name, value in sorted(fixtures.values.items(), key=lambda kv: -len(kv[1])):
            text = text.replace(value, "{" + name + "}")
        return text.replace("|", "\\|")

    print("| case | command (after `python -m moomins.train`) | exit | message |\n| --- | --- | --- | --- |")
    for case in CASES:
        outcome = outcomes[case.name]
        command = " ".join(case.command())
        print(f"| {case.name} | `{command}` | {outcome.code} | {shorten(message(outcome, case))} |")


if __name__ == "__main__" and sys.argv[1:] == ["--print"]:
    sys.path.insert(0, str(REPO))
    with tempfile.TemporaryDirectory() as tmp:
        made = make_fixtures(Path(tmp) / "fixtures")
        print_table(run_catalogue(made, Path(tmp)), made)
