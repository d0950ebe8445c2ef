"""The progress bar of a run: step, loss, surfel count and, once evaluated, MRE."""

from __future__ import annotations

from typing import Any, Optional

import lightning as L
from lightning.pytorch.callbacks import TQDMProgressBar

from moomins.callbacks.evaluation import EvaluationCallback


class MooMInsProgressBar(TQDMProgressBar):
    """TQDM bar with step, loss, surfel count and (once evaluated) MRE in degrees.

    Args:
        evaluation: the run's evaluation callback (its latest MRE is shown); None: no MRE.
        refresh_rate: redraw every this many steps (the run's ``trainer.log_every_n_steps``: the
            loss shown changes only on the steps that log it).
    """

    def __init__(self, evaluation: Optional[EvaluationCallback] = None, refresh_rate: int = 1) -> None:
        super().__init__(refresh_rate=max(1, int(refresh_rate)))
        self.evaluation = evaluation

    def get_metrics(self, trainer: L.Trainer, pl_module: L.LightningModule) -> dict[str, Any]:
        logged = super().get_metrics(trainer, pl_module)
        shown: dict[str, Any] = {"step": int(trainer.global_step)}
        for source, name in (("loss/total", "loss"), ("surfels", "surfels")):
            if source in logged:
                shown[name] = logged[source]
        if "surfels" in shown:
            try:
                shown["surfels"] = int(float(shown["surfels"]))
            except (TypeError, ValueError):
                pass
        mre = self.evaluation.latest_mre if self.evaluation is not None else None
        if mre is not None:
            shown["mre"] = f"{float(mre):.3f}"
        return shown


__all__ = ["MooMInsProgressBar"]
