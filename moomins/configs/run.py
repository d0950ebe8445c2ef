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

    max_steps: int = 3000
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
    # Resume from a checkpoint of an earlier run of the same config (RUN/tensorboard/checkpoints/
    # *.ckpt; the surfel count may have changed since the start).
    ckpt_path: Optional[str] = None


__all__ = ["TrainConfig", "TrainerConfig", "RasterizerConfig"]
