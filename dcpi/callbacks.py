"""Lightning callbacks of dcpi-depth."""
from __future__ import annotations

import logging
from typing import Optional

from lightning.pytorch.callbacks import ModelCheckpoint

log = logging.getLogger(__name__)


class DCPICheckpoint(ModelCheckpoint):
    """ModelCheckpoint that keeps ``last.ckpt`` plus the best checkpoint on the validation
    metric: ``val/abs_rel`` (median-scaled, lower is better) when the validation set has GT
    depth (the DataModule's ``val_has_depth_gt`` is True), otherwise the validation
    photometric loss ``val/photometric``.

    Args:
        monitor: ``"auto"`` (the rule above) or an explicit logged metric.
        every_n_train_steps: also checkpoint every N training steps (for resuming long runs).
    """

    def __init__(self, monitor: str = "auto", save_top_k: int = 1, save_last: bool = True,
                 every_n_train_steps: Optional[int] = None, dirpath: Optional[str] = None,
                 filename: Optional[str] = None) -> None:
        self._auto = monitor == "auto"
        super().__init__(dirpath=dirpath, filename=filename, monitor=None if self._auto else monitor, mode="min",
                         save_top_k=save_top_k, save_last=save_last, every_n_train_steps=every_n_train_steps,
                         auto_insert_metric_name=False)

    def setup(self, trainer, pl_module, stage: str) -> None:
        if self._auto and self.monitor is None:
            dm = getattr(trainer, "datamodule", None)
            has_gt = bool(getattr(dm, "val_has_depth_gt", False))
            self.monitor = "val/abs_rel" if has_gt else "val/photometric"
            if self.filename is None:
                self.filename = "epoch{epoch:03d}-step{step}-" + ("absrel{val/abs_rel:.4f}" if has_gt else "photo{val/photometric:.4f}")
            log.info("DCPICheckpoint monitors %s", self.monitor)
            # ModelCheckpoint with save_top_k > 0 needs a monitor from here on
        super().setup(trainer, pl_module, stage)
