"""The training data of one scene: every item is one step's instance dropout and masked target.

MooMIns trains on the same single image every step; what changes from step to step is the kept
set Q (instance dropout, r_j: ``model.instance_dropout``), the masks aggregated over Q and the
random background colour (Sec. 4.4). Items are seeded by (seed, step), so a run is reproducible and an item does
not depend on the order in which items are drawn.
"""

from __future__ import annotations

from typing import Callable, Optional

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Subset

from moomins.errors import ConfigError
from moomins.masking import InstanceMaskBits, MaskedTargets, targets_from_masks
from moomins.scene import MultiInstanceScene


def sample_kept_instances(active: Tensor, rate: float, generator: torch.Generator) -> Tensor:
    """(J,) bool kept set Q: each active instance survives with probability 1 - r_j.

    Removed instances are never kept; at least one active instance always is (an empty render
    would carry no signal).
    """
    if not bool(active.any()):
        raise ConfigError("no active instance left to render")
    draw = torch.rand(active.shape[0], generator=generator)
    kept = active & (draw >= rate)
    if not bool(kept.any()):
        candidates = torch.nonzero(active, as_tuple=False).squeeze(1)
        kept[candidates[torch.randint(candidates.numel(), (1,), generator=generator)]] = True
    return kept


def background_colour(mode: str, channels: int, generator: torch.Generator) -> Tensor:
    """(C,) background for this step: a uniform random colour, or fixed black / white.

    The random colour keeps dark surfels from hiding in the background (GaussianObject, and
    the paper's "w/o rand bg" ablation uses a fixed one).
    """
    if mode == "random":
        return torch.rand(channels, generator=generator)
    if mode == "black":
        return torch.zeros(channels)
    if mode == "white":
        return torch.ones(channels)
    raise ConfigError(f"model.background must be random, black or white, got {mode!r}")


class InstanceDropoutDataset(Dataset):
    """Item k = the :class:`~moomins.masking.MaskedTargets` of training step k (see the module docstring).

    Args:
        scene: the scene (image and masks).
        steps: the number of items (the run's length).
        instance_dropout: r_j (``model.instance_dropout``).
        background: ``model.background`` (random | black | white).
        seed: the run's seed; item k draws from a generator seeded by (seed, k).
        mask_band_px: ``model.mask_band_px`` (0: no band).
        active: () -> (J,) bool, the instances still in play (all when None).
    """

    def __init__(
        self,
        scene: MultiInstanceScene,
        *,
        steps: int,
        instance_dropout: float,
        background: str,
        seed: int,
        mask_band_px: int,
        active: Optional[Callable[[], Tensor]] = None,
    ) -> None:
        self.mask_band_px = int(mask_band_px)
        self.image = torch.from_numpy(np.ascontiguousarray(scene.image)).float()
        self.visible = torch.from_numpy(np.ascontiguousarray(scene.visible_masks))
        self.amodal = torch.from_numpy(np.ascontiguousarray(scene.amodal_masks))
        self.mask_bits = InstanceMaskBits.of(self.visible, self.amodal)
        self.steps = int(steps)
        self.rate = float(instance_dropout)
        self.background = background
        self.seed = int(seed)
        all_active = torch.ones(self.visible.shape[0], dtype=torch.bool)
        self._active = active or (lambda: all_active)
        if not 0.0 <= self.rate < 1.0:
            raise ConfigError(f"model.instance_dropout must be in [0, 1), got {self.rate}")

    def __len__(self) -> int:
        return self.steps

    def __getitem__(self, step: int) -> MaskedTargets:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + int(step))
        active = self._active().detach().cpu().bool()
        kept = sample_kept_instances(active, self.rate, generator)
        bg = background_colour(self.background, self.image.shape[-1], generator)
        return targets_from_masks(self.image, self.mask_bits.aggregate(kept), kept, bg, self.mask_band_px,
                                  step=int(step))


class MultiInstanceDataModule(L.LightningDataModule):
    """A LightningDataModule over the items of ONE scene (batch size 1, no workers: items are cheap)."""

    def __init__(self, dataset: InstanceDropoutDataset) -> None:
        super().__init__()
        self.dataset = dataset

    def train_dataloader(self) -> DataLoader:
        # Item k is step k's draw (seeded by k): a run resumed at step s continues with item s
        # instead of replaying the first draws. Lightning asks for the loader after restoring.
        start = int(self.trainer.global_step) if self.trainer is not None else 0
        items = self.dataset if start == 0 else Subset(self.dataset, range(start, len(self.dataset)))
        return DataLoader(items, batch_size=None, shuffle=False, num_workers=0)
