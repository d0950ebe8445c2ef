"""The run folder's lifecycle: whether a folder holds a run, its ``status.json``, its files written atomically.

``status.json`` = ``{"status": "running"|"finished"|"failed"|"interrupted", "message", "pid",
"step"}``, replaced atomically at the start of a run, at every checkpoint and when the run ends;
:func:`read_status` reads a ``running`` status whose process is gone as ``interrupted`` (a run
killed with SIGKILL cannot say so itself). A folder holds a run when it has ``metrics.json``,
``status.json`` or ``checkpoints/``; Hydra's own ``.hydra/`` and ``train.log`` do not count, Hydra
writes them before any moomins code runs. A run into a folder that holds one is refused unless
``overwrite=true`` (the earlier run's outputs are removed first) or ``resume=DIR``.

``resume=DIR`` continues the run in DIR from ``DIR/checkpoints/last.ckpt`` with DIR's saved
config (``.hydra/config.yaml``): :func:`prepare_command_line` makes DIR Hydra's run folder and keeps
Hydra from rewriting that config; :func:`prepare_run` refuses overrides that differ from it (only
``trainer.max_steps`` may grow: the schedules then scale to the new length, so the steps left follow
the longer run's schedule). A folder named with ``hydra.run.dir=`` is checked before Hydra writes
into it; other folders (a multirun's) once the config is composed.

Every file of a run is written under a temporary name in its folder and renamed onto its name
(:func:`atomic_write`), so a reader, or a kill, never sees half a file.
"""

from __future__ import annotations

import datetime
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Optional

from omegaconf import DictConfig, OmegaConf

from moomins.errors import ConfigError

log = logging.getLogger("moomins")

STATUS_FILE = "status.json"
CHECKPOINT = Path("checkpoints") / "last.ckpt"
LOG_FILE = "train.log"  # Hydra's log of the job (the job is named after moomins/train.py)
STATUSES = ("running", "finished", "failed", "interrupted")
# What marks a folder as holding a run, and what overwrite=true removes besides.
RUN_MARKERS = ("metrics.json", STATUS_FILE, "checkpoints")
RUN_OUTPUTS = RUN_MARKERS + ("poses.json", "canonical.ply", "renders", "tensorboard", "results_bop.csv",
                             "time_budget.json")


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """``write(tmp)`` a file at a temporary name beside ``path`` (same extension: writers that pick
    the format by it keep working), then rename it onto ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: Path, payload: Any, default: Optional[Callable[[Any], Any]] = None) -> None:
    """``payload`` as indented JSON at ``path``, atomically."""
    text = json.dumps(payload, indent=2, default=default)
    atomic_write(path, lambda tmp: tmp.write_text(text))


def write_status(run_dir: Path, status: str, step: int, message: str = "") -> None:
    """Replace ``run_dir/status.json`` (this process's pid)."""
    assert status in STATUSES, status
    write_json(Path(run_dir) / STATUS_FILE, {"status": status, "message": message, "pid": os.getpid(),
                                             "step": int(step)})


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def read_status(run_dir: Path) -> Optional[dict[str, Any]]:
    """``run_dir/status.json`` (None when there is none); a ``running`` status whose pid is gone
    reads as ``interrupted``. ConfigError naming the file when it is not a status."""
    path = Path(run_dir) / STATUS_FILE
    if not path.is_file():
        return None
    try:
        status = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a run status ({exc}); remove it, or overwrite=true to clear the run") from None
    if not isinstance(status, dict) or status.get("status") not in STATUSES:
        raise ConfigError(f"{path}: not a run status; remove it, or overwrite=true to clear the run")
    if status["status"] == "running" and not _process_exists(int(status.get("pid", -1))):
        status = {**status, "status": "interrupted",
                  "message": f"process {status.get('pid')} ended without saying why (killed?)"
                             + (f" at step {status['step']}" if status.get("step") is not None else "")}
    return status


def append_to_log(run_dir: Path, message: str) -> None:
    """One line at the end of ``run_dir/train.log``, in the layout of Hydra's log lines."""
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M:%S,%f")[:-3]
    with open(Path(run_dir) / LOG_FILE, "a") as file:
        file.write(f"[{stamp}][moomins][ERROR] - {message}\n")


def run_markers(run_dir: Path) -> list[str]:
    """The names of what makes ``run_dir`` hold a run (empty: a fresh folder)."""
    return [name for name in RUN_MARKERS if (Path(run_dir) / name).exists()]


def _not_running(run_dir: Path) -> None:
    try:
        status = read_status(run_dir)
    except ConfigError:  # an unreadable status: overwrite=true may clear it
        return
    if status is not None and status["status"] == "running" and int(status["pid"]) != os.getpid():
        raise ConfigError(f"{run_dir}: process {status['pid']} is still running there; wait for it or stop it")


def check_free(run_dir: Path, overwrite: bool, resume: Optional[str]) -> None:
    """ConfigError when ``run_dir`` holds a run and neither ``overwrite`` nor ``resume`` is given, or
    when another process is running there; it writes nothing."""
    _not_running(run_dir)
    found = run_markers(run_dir)
    if found and not overwrite and not resume:
        raise ConfigError(f"{run_dir} already holds a run ({', '.join(found)}): overwrite=true to clear it, "
                          f"or resume={run_dir} to continue it")


def clear_run(run_dir: Path) -> None:
    """Remove the outputs of an earlier run from ``run_dir`` (``overwrite=true``); .hydra/ and train.log stay."""
    run_dir = Path(run_dir)
    paths = [run_dir / name for name in RUN_OUTPUTS] + sorted(run_dir.glob("mesh*.ply"))
    removed = [path.name for path in paths if path.exists() or path.is_symlink()]
    for path in paths:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    if removed:
        log.info("overwrite=true: removed the earlier run's %s from %s", ", ".join(removed), run_dir)


def _overrides(argv: list[str]) -> dict[str, Any]:
    """The ``key=value`` overrides of a command line (options such as ``-m`` left out); {} when
    Hydra's parser rejects them (Hydra reports that itself)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides([arg for arg in argv if not arg.startswith("-")])
    except Exception:  # noqa: BLE001 - any parse error is Hydra's to report, with its own message
        return {}
    return {override.key_or_group: override.value() for override in parsed}


def prepare_command_line(argv: list[str]) -> list[str]:
    """The arguments Hydra gets: ``resume=DIR`` makes DIR the run folder (``hydra.run.dir=DIR``) and
    keeps Hydra from rewriting DIR/.hydra/ (its config.yaml is the saved config that resume reads).
    A named run folder (``hydra.run.dir=DIR``) that holds a run is refused here already, before Hydra
    writes into it, unless overwrite= or resume= is given (then :func:`prepare_run` decides)."""
    given = _overrides(argv)
    resume, run_dir = given.get("resume"), given.get("hydra.run.dir")
    if resume:
        if not Path(str(resume)).is_dir():  # before Hydra creates it
            raise ConfigError(f"resume={resume}: no such run folder (resume= names the folder of an earlier run)")
        if run_dir is not None:
            _same_folder(Path(str(resume)), Path(str(run_dir)))
        extra = [] if run_dir is not None else [f"hydra.run.dir={resume}"]
        return [*argv, *extra, "hydra.output_subdir=null"]
    if run_dir is not None and "overwrite" not in given:
        check_free(Path(str(run_dir)), overwrite=False, resume=None)
    return argv


def _same_folder(resume: Path, run_dir: Path) -> None:
    if resume.resolve() != run_dir.resolve():
        raise ConfigError(f"resume={resume} continues the run in {resume}; drop hydra.run.dir={run_dir}")


def _leaves(node: Any, prefix: str = "") -> dict[str, Any]:
    """{dotted key: value} of every leaf of a resolved container."""
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for key, value in node.items():
            out.update(_leaves(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: node}


# What a resumed run may set differently from the run it continues.
RESUME_KEYS = ("resume", "overwrite", "trainer.max_steps")


def conflicting_keys(cfg: DictConfig, saved: DictConfig, overridden: list[str]) -> list[str]:
    """The keys under the command line's ``overridden`` keys whose composed value differs from the
    saved config's (a value the command line leaves missing does not conflict)."""
    composed = _leaves(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False))
    before = _leaves(OmegaConf.to_container(saved, resolve=True, throw_on_missing=False))
    conflicts = []
    for key, value in composed.items():
        if key in RESUME_KEYS or value == "???":
            continue
        if any(key == given or key.startswith(given + ".") for given in overridden) and before.get(key) != value:
            conflicts.append(key)
    return conflicts


def prepare_run(cfg: DictConfig, run_dir: Path, overridden: list[str]) -> Optional[DictConfig]:
    """The config to run in ``run_dir``: ``cfg`` itself, or with ``resume=DIR`` the saved config of
    the run in DIR (``trainer.max_steps`` may grow). None: the run to resume is finished, nothing
    to do. ConfigError when the folder holds a run that this one may not touch; writes nothing."""
    if not cfg.get("resume"):
        check_free(run_dir, bool(cfg.get("overwrite")), None)
        return cfg
    resume = Path(str(cfg.resume))
    _same_folder(resume, Path(run_dir))
    saved_file, checkpoint = resume / ".hydra" / "config.yaml", resume / CHECKPOINT
    if not saved_file.is_file():
        raise ConfigError(f"resume={resume}: {saved_file} not found (is {resume} a moomins run folder?)")
    _not_running(resume)
    status = read_status(resume)
    if not checkpoint.is_file():
        raise ConfigError(f"resume={resume}: no checkpoint {checkpoint} to continue from; start the run again "
                          f"with overwrite=true")
    saved = OmegaConf.load(saved_file)
    conflicts = conflicting_keys(cfg, saved, overridden)
    if conflicts:
        verb, them = ("differs", "it") if len(conflicts) == 1 else ("differ", "them")
        raise ConfigError(f"resume={resume}: {', '.join(conflicts)} {verb} from the run's saved config {saved_file}; "
                          f"a resumed run continues that config: drop {them} (only trainer.max_steps may grow)")
    steps, saved_steps = int(cfg.trainer.max_steps), int(saved.trainer.max_steps)
    if "trainer.max_steps" not in overridden:
        steps = saved_steps
    if steps < saved_steps:
        raise ConfigError(f"resume={resume}: trainer.max_steps={steps} is below the run's {saved_steps}; a resumed "
                          f"run can only be extended (trainer.max_steps >= {saved_steps})")
    if status is not None and status["status"] == "finished" and int(status["step"]) == steps:
        print(f"{resume} is finished ({steps} steps); nothing to do")
        return None
    merged = OmegaConf.merge(saved, {"resume": str(resume), "overwrite": False, "trainer": {"max_steps": steps}})
    if steps > saved_steps:
        done = "the checkpoint's step" if status is None else f"step {status['step']}"
        log.info("resume=%s: trainer.max_steps %d -> %d; every schedule scales with trainer.max_steps, so the steps "
                 "from %s on follow the schedule of a %d-step run, those before followed a %d-step one (the "
                 "result is that of neither run)", resume, saved_steps, steps, done, steps, saved_steps)
    return merged


def record_steps(run_dir: Path, steps: int) -> None:
    """A resumed run that grew ``trainer.max_steps`` records it in the folder's saved config, so that
    the next ``resume=DIR`` continues the longer run (a run started in-process has no saved config)."""
    path = Path(run_dir) / ".hydra" / "config.yaml"
    if not path.is_file():
        return
    saved = OmegaConf.load(path)
    if int(saved.trainer.max_steps) != int(steps):
        saved.trainer.max_steps = int(steps)
        text = OmegaConf.to_yaml(saved)
        atomic_write(path, lambda tmp: tmp.write_text(text))


__all__ = ["prepare_command_line", "prepare_run", "record_steps", "conflicting_keys", "atomic_write", "write_json", "write_status", "read_status", "append_to_log", "run_markers",
           "check_free", "clear_run", "STATUS_FILE", "CHECKPOINT", "LOG_FILE", "STATUSES"]
