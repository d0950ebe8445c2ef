"""The one validation pass of ``python -m moomins.train``: every input a user can get wrong is
refused before any long work (segmentation, SfM, training), with one line naming the option or
file and the fix.

* :func:`check_command_line` (before Hydra starts, which would fail inside its own start-up)
  checks that ``hydra.run.dir`` / ``hydra.sweep.dir`` given on the command line can be written,
  and that no value holds an unquoted ``=``.
* :func:`validate_config` (before reading the scene) checks the composed config alone: unknown
  keys, the range of every number (:data:`RANGES` over the schemas' fields), the choices of the
  string options (:data:`CHOICES`), the registered names, and that the accelerator and the
  rasterizer backend can run here.
* :func:`validate_run` (after reading the scene) runs :func:`validate_config` and the checks that
  need the scene: the initialiser's needs (GT poses) and the checkpoint (readable, of this scene).

``trainer.max_steps=0`` runs the same pass, so "valid" means that the run would start.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import MISSING as NO_DEFAULT, fields, is_dataclass
from fnmatch import fnmatch
from pathlib import Path
from typing import Any, Optional, Sequence

from omegaconf import DictConfig, ListConfig, OmegaConf

from moomins.configs.store import check_config
from moomins.errors import BackendUnavailableError, ConfigError
from moomins.scene import MultiInstanceScene

# (pattern of the dotted key, low, high, low excluded): the first pattern that matches a key
# applies; every other number of the schemas is a count, a step, a rate, a weight or a length,
# so finite and >= 0. Seeds must fit the 32 bits numpy's and Lightning's generators take.
RANGES: tuple[tuple[str, float, Optional[float], bool], ...] = (
    ("seed", 0, 2**32 - 1, False),
    ("data.seed", 0, 2**32 - 1, False),
    ("init.rot_deg", 0, 180, False),
    ("model.surfels.opacity", 0, 1, True),
    ("model.surfels.hull_opacity", 0, 1, True),
    ("callbacks.adc.reset_opacity", 0, 1, True),
    ("*fraction*", 0, 1, False),
    ("*dropout", 0, 1, False),
    ("*visib_fract_min", 0, 1, False),
    ("*opacity", 0, 1, False),
    ("model.loss.lambda_ssim", 0, 1, False),
    ("segmenter.confidence", 0, 1, False),
    ("init.stop_quality", 0, 1, False),
    ("init.*.ratio", 0, 1, False),
    ("init.radius_scale", 0, None, True),
    ("init.radius", 0, None, True),
    ("trainer.time_budget_s", 0, None, True),
    ("*.schedule_scale", 0, None, True),
    ("callbacks.mesh_eval.icp_scale_range", 0, None, True),
    ("callbacks.mesh_eval.mesh.*", 0, None, True),
    # counts of things and intervals in steps that must be at least one
    ("model.surfels.count", 1, None, False),
    ("model.surfels.hull_resolution", 1, None, False),
    ("*reference_steps", 1, None, False),
    ("callbacks.adc.densify_every", 1, None, False),
    ("callbacks.adc.reset_every", 1, None, False),
    ("callbacks.adc.min_interval", 1, None, False),
    ("callbacks.adc.min_reset_every", 1, None, False),
    ("callbacks.adc.max_surfels", 1, None, False),
    ("trainer.log_every_n_steps", 1, None, False),
    ("data.downscale", 1, None, False),
    ("data.instances", 1, None, False),
    ("data.width", 1, None, False),
    ("data.height", 1, None, False),
)
# String options with a closed set of values (a Union with numbers: the strings it may be).
CHOICES: dict[str, tuple[str, ...]] = {
    "model.background": ("random", "black", "white"),
    "model.surfels.albedo_init": ("constant", "project"),
    "model.surfels.geometry": ("init", "hull"),
    "model.normal_depth": ("median", "expected"),
    "model.schedule_scale": ("auto",),
    "callbacks.adc.schedule_scale": ("auto",),
    "callbacks.adc.mode": ("multi_instance", "standard", "off"),
    "callbacks.mesh_eval.stages": ("init", "final"),
    "callbacks.mesh_eval.mesh.depth": ("median", "expected"),
    "init.radius": ("diameter", "silhouette"),
}
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps")
_CHECKPOINT_HINT = "pass a .ckpt file that a run of this scene wrote (RUN/checkpoints/last.ckpt)"


def validate_config(cfg: DictConfig) -> None:
    """ConfigError for the first problem of the composed ``cfg`` that needs no scene to see."""
    from moomins.registry import INITIALISERS, RASTERIZERS, SCENE_READERS, SEGMENTERS

    check_config(cfg)
    reader = cfg.data.get("reader")
    _check_name(SCENE_READERS, f"data.reader={reader}", reader, "data.reader")
    _check_name(INITIALISERS, f"init.name={cfg.init.name}", cfg.init.name, "init=NAME")
    _check_name(SEGMENTERS, f"segmenter.name={cfg.segmenter.name}", cfg.segmenter.name, "segmenter=NAME")
    # missing_keys names them from the root of the composed config (data.scene_dir)
    missing = sorted(key if key.startswith("data.") else f"data.{key}" for key in OmegaConf.missing_keys(cfg.data))
    if missing:
        raise ConfigError(f"the {reader} reader needs {', '.join(missing)}; fix: set it on the command line "
                          f"({missing[0]}=...)")
    check_values(cfg)
    check_accelerator(str(cfg.trainer.accelerator))
    check_rasterizer(str(cfg.rasterizer.name))


def validate_run(cfg: DictConfig, scene: MultiInstanceScene) -> None:
    """The whole pass: :func:`validate_config` and the checks that need the loaded ``scene``
    (masks for segmenter=gt, GT poses for init=gt_noise, the checkpoint's match)."""
    from moomins.registry import SEGMENTERS

    validate_config(cfg)
    if str(cfg.segmenter.name) == "gt":
        SEGMENTERS.get("gt")(scene, cfg.segmenter)  # instant: it refuses a scene without masks
    if str(cfg.init.name) == "gt_noise" and (scene.gt_R is None or scene.gt_t is None):
        raise ConfigError(f"init=gt_noise perturbs ground-truth poses, and {scene.source} has none; "
                          "fix: init=sfm (poses from the photo), or a scene with GT poses (data=bop, data=synthetic)")
    if cfg.get("ckpt_path") is not None:
        check_checkpoint(str(cfg.ckpt_path), cfg, scene)


# --------------------------------------------------------------------------- values
def check_values(cfg: DictConfig) -> None:
    """Every number of ``cfg``'s schema-typed nodes finite and in :data:`RANGES`; every string
    option of :data:`CHOICES` one of its values."""
    for path, value, default in _leaves(cfg, ""):
        items = list(value) if isinstance(value, ListConfig) else [value]
        for item in items:
            if isinstance(item, str) and path in CHOICES and item not in CHOICES[path]:
                raise ConfigError(f"{path}={item} is not one of {', '.join(CHOICES[path])}; "
                                  f"fix: {_example(path, default)}")
            if isinstance(item, (int, float)) and not isinstance(item, bool):
                _check_number(path, item, default)


def _leaves(node: DictConfig, where: str) -> list[tuple[str, Any, Any]]:
    """(dotted key, value, schema default) of every value under the dataclass-typed nodes of ``node``."""
    schema = OmegaConf.get_type(node)
    if not is_dataclass(schema):
        return []  # a free mapping (illumination keyword arguments): its owner checks it
    defaults = {f.name: _default(f) for f in fields(schema)}
    found: list[tuple[str, Any, Any]] = []
    for key in node.keys():
        if key == "hydra":
            continue
        path = f"{where}.{key}" if where else str(key)
        if OmegaConf.is_missing(node, key):
            continue  # a required value nobody set: validate_config names it
        child = node[key]
        if isinstance(child, DictConfig):
            found.extend(_leaves(child, path))
        elif child is not None:
            found.append((path, child, defaults.get(key)))
    return found


def _default(field: Any) -> Any:
    if field.default is not NO_DEFAULT:
        return field.default
    return field.default_factory() if field.default_factory is not NO_DEFAULT else None


def _check_number(path: str, value: float, default: Any) -> None:
    low, high, low_open = next(((lo, hi, op) for pattern, lo, hi, op in RANGES if fnmatch(path, pattern)),
                               (0, None, False))
    kind = "an integer" if isinstance(value, int) else "a number"
    if not math.isfinite(value):
        raise ConfigError(f"{path} must be a finite number, got {value}; fix: {_example(path, default)}")
    if value < low or (low_open and value == low) or (high is not None and value > high):
        bound = f"in ({low}, {high}]" if low_open and high is not None else \
            f"> {low}" if low_open else f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ConfigError(f"{path} must be {kind} {bound}, got {value}; fix: {_example(path, default)}")


def _example(path: str, default: Any) -> str:
    if default is None or default == "???":
        return f"set {path} to a valid value"
    shown = "[" + ",".join(str(v) for v in default) + "]" if isinstance(default, (list, tuple)) else default
    return f"{path}={shown} (the default)"


def _check_name(registry: Any, given: str, name: Any, option: str) -> None:
    if name not in registry:
        known = ", ".join([*registry.aliases(), *registry.names()])
        raise ConfigError(f"{given} is not a known {registry.kind}; fix: {option} with one of {known}")


# --------------------------------------------------------------------------- where it runs
def check_accelerator(accelerator: str) -> None:
    """ConfigError for an accelerator Lightning does not know, or one this machine lacks."""
    import torch

    if accelerator not in ACCELERATORS:
        raise ConfigError(f"trainer.accelerator={accelerator} is not an accelerator; "
                          f"fix: trainer.accelerator= one of {', '.join(ACCELERATORS)}")
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError(f"trainer.accelerator={accelerator} needs a CUDA GPU and none is available here; "
                          "fix: trainer.accelerator=cpu (or auto)")
    if accelerator == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("trainer.accelerator=mps needs Apple's MPS and it is not available here; "
                          "fix: trainer.accelerator=cpu (or auto)")


def check_rasterizer(name: str) -> None:
    """ConfigError for an unknown rasterizer, or a backend that cannot run here ("auto" always can)."""
    from moomins.registry import RASTERIZERS

    _check_name(RASTERIZERS, f"rasterizer={name}", name, "rasterizer=NAME")
    if name == "gsplat":
        from moomins.rasterizers.gsplat_backend import gsplat_unavailable_reason

        why = gsplat_unavailable_reason()
        if why is not None:
            raise ConfigError(f"rasterizer=gsplat cannot run here: {why}; fix: rasterizer=cpu or rasterizer=torch "
                              "(or rasterizer=auto, the fastest that runs)")
    if name == "cpu":
        from moomins.rasterizers.cpu.build import load_library

        try:
            load_library()
        except BackendUnavailableError as error:
            reason = str(error).splitlines()[0].split(". ")[0]
            raise ConfigError(f"rasterizer=cpu cannot run here ({reason}); fix: rasterizer=torch "
                              "(or rasterizer=auto)") from None


# --------------------------------------------------------------------------- files
def check_checkpoint(path: str, cfg: DictConfig, scene: MultiInstanceScene) -> None:
    """ConfigError unless ``path`` is a checkpoint that ``torch.load(weights_only=True)`` reads and
    whose tensors fit ``scene`` (instances, channels, camera) and the model's illumination."""
    import torch

    file = Path(path)
    if not file.is_file():
        what = "a folder" if file.is_dir() else "no such file"
        raise ConfigError(f"ckpt_path={path}: {what}; fix: {_CHECKPOINT_HINT}")
    try:
        checkpoint = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, not a torch file, pickled objects: all unreadable
        reason = (str(error).splitlines() or [""])[0].split(". ")[0][:100]
        raise ConfigError(f"ckpt_path={path} cannot be read as a checkpoint ({type(error).__name__}: {reason}); "
                          f"fix: {_CHECKPOINT_HINT} (a run killed while saving leaves a truncated one)") from None
    state = checkpoint.get("state_dict") if isinstance(checkpoint, dict) else None
    if not isinstance(state, dict) or "poses.rot6d" not in state:
        raise ConfigError(f"ckpt_path={path} is not a moomins checkpoint (no poses in its state_dict); "
                          f"fix: {_CHECKPOINT_HINT}")
    step = int(checkpoint.get("global_step", 0))
    if 0 < int(cfg.trainer.max_steps) <= step:  # (max_steps=0 only validates)
        raise ConfigError(f"ckpt_path={path} is at step {step}, and trainer.max_steps={cfg.trainer.max_steps} leaves "
                          f"nothing to train; fix: trainer.max_steps above {step} (resume=RUN_DIR continues a run "
                          "in its own folder with its own config)")
    differences = checkpoint_differences(state, cfg, scene)
    if differences:
        raise ConfigError(f"ckpt_path={path} is not of this scene ({scene.source}): {'; '.join(differences)}; "
                          f"fix: {_CHECKPOINT_HINT}, or the data.* options of the checkpoint's scene")


def checkpoint_differences(state: dict[str, Any], cfg: DictConfig, scene: MultiInstanceScene) -> list[str]:
    """What in the checkpoint's ``state`` dict does not fit the scene and the model config."""
    import torch

    from moomins.build import model_config
    from moomins.models.illumination import Illumination

    found = []
    # A segmenter finds the instances later: their count is known only after segmentation.
    instances = int(state["poses.rot6d"].shape[0])
    if str(cfg.segmenter.name) == "gt" and instances != scene.J:
        found.append(f"{instances} instances in the checkpoint, {scene.J} in the scene")
    surfels = {name: tuple(t.shape) for name, t in state.items() if name.startswith("surfels.params.")}
    if len({shape[0] for shape in surfels.values()}) > 1:
        found.append(f"surfel tensors of different counts ({surfels})")
    albedo = state.get("surfels.params.albedo")
    if albedo is not None and albedo.ndim == 2 and albedo.shape[1] != scene.channels:
        found.append(f"{albedo.shape[1]}-channel surfels, a {scene.channels}-channel image")
    K = state.get("K")
    if K is not None and not torch.allclose(K.double(), torch.as_tensor(scene.K).double(), rtol=1e-4):
        found.append(f"camera fx={float(K[0, 0]):.1f} in the checkpoint, fx={float(scene.K[0, 0]):.1f} in the scene")
    expected = Illumination(**vars(model_config(cfg).illumination)).state_dict()
    for name, tensor in expected.items():
        saved = state.get(f"illumination.{name}")
        if saved is not None and tuple(saved.shape) != tuple(tensor.shape):
            found.append(f"illumination.{name} {tuple(saved.shape)} in the checkpoint, {tuple(tensor.shape)} "
                         "from model.illumination")
    return found


def check_command_line(argv: Sequence[str]) -> None:
    """ConfigError for what Hydra would refuse in its own start-up with a traceback or a message
    naming neither the option nor the fix: a value with an unquoted ``=`` (Lightning's checkpoint
    names, ``epoch=0-step=10.ckpt``), and a ``hydra.run.dir=`` or ``hydra.sweep.dir=`` that cannot
    be created or written."""
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key.startswith("-") or "${" in value:
            continue
        if "=" in value and value[:1] not in "'\"":
            raise ConfigError(f"{arg}: Hydra cannot read an unquoted '=' inside a value; "
                              f"fix: quote the value, e.g. \"{key}='{value}'\" (or rename the file)")
        if key.lstrip("+~") in ("hydra.run.dir", "hydra.sweep.dir"):
            _check_folder(key, value)


def _check_folder(key: str, value: str) -> None:
    folder = Path(value.strip("'\""))
    existing = next(p for p in (folder, *folder.parents) if p.exists())  # "." or "/" at worst
    if not existing.is_dir():
        raise ConfigError(f"{key}={value}: {existing} is a file, not a folder; fix: {key}= a folder path "
                          "(or move the file away)")
    try:
        tempfile.TemporaryDirectory(dir=existing).cleanup()
    except OSError as error:
        raise ConfigError(f"{key}={value}: cannot write in {existing} ({error.strerror}); "
                          f"fix: {key}= a folder you can write, e.g. {key}=outputs/run") from None


__all__ = ["validate_config", "validate_run", "check_values", "check_accelerator", "check_rasterizer",
           "check_checkpoint", "checkpoint_differences", "check_command_line", "RANGES", "CHOICES"]
