"""The ``rasterizer`` and ``trainer`` groups and the top level of ``conf/train.yaml``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional, Union

from omegaconf import MISSING

from moomins.configs.callbacks import CallbacksConfig
from moomins.configs.model import ModelConfig


@dataclass
class RasterizerConfig:
    """``rasterizer=NAME``: the backend (moomins/rasterizers/base.py for the contract); auto picks the fastest."""

    name: str = "auto"  # auto | torch | cpu | gsplat (or a plugin's name)


@dataclass
class TrainerConfig:
    """``trainer``: Lightning Trainer arguments (manual optimisation: one optimiser step per training step)."""

    # 1500: the default model's run of 40 dice at 640x480 takes ~6 min on a 2-core CPU, everything
    # included (issue 11's note); the paper's GPU schedule is 30000 (model=paper, the _gpu experiments)
    max_steps: int = 1500
    # Seconds of optimisation: when set, max_steps is planned from it once, at the start, from a
    # step time measured here, saved with the run and repeated on resume (moomins/time_budget.py).
    time_budget_s: Optional[float] = None
    accelerator: str = "auto"
    devices: Union[int, str] = 1
    log_every_n_steps: int = 10
    enable_progress_bar: bool = True
    deterministic: bool = False  # kept for the command line; the Trainer is not given it (runs are seeded)


@dataclass
class TrainConfig:
    """The composed config of ``python -m moomins.train`` (``conf/train.yaml``).

    ``data``, ``init`` and ``segmenter`` have one schema per option (:mod:`moomins.configs.data`,
    :mod:`moomins.configs.initialisation`), so they are typed by the option's file.
    """

    data: Any = MISSING
    model: ModelConfig = field(default_factory=ModelConfig)
    rasterizer: RasterizerConfig = field(default_factory=RasterizerConfig)
    init: Any = MISSING
    segmenter: Any = MISSING
    callbacks: CallbacksConfig = field(default_factory=CallbacksConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    seed: int = 0
    tag: Optional[str] = None  # a short free-text name of the run (experiments set theirs)
    # Start from a checkpoint file of an earlier run of the same config (e.g. RUN/checkpoints/
    # last.ckpt; the surfel count may have changed since the start), in a new run folder.
    ckpt_path: Optional[str] = None
    # Continue the run in this folder from its checkpoints/last.ckpt, with its saved config
    # (.hydra/config.yaml) and in the same folder; only trainer.max_steps may grow.
    resume: Optional[str] = None
    overwrite: bool = False  # a run into a folder that holds a run: remove that run's outputs first
    # RUN/checkpoints/last.ckpt every this many steps (0: only at the end and on SIGINT/SIGTERM).
    # A key of the run, beside resume and ckpt_path, not of a callback: it is part of the run
    # folder's contract (moomins.run_folder), and no result depends on it.
    checkpoint_every: int = 100


__all__ = ["TrainConfig", "TrainerConfig", "RasterizerConfig"]
