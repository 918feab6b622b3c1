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

    # Lightning >= 2.6 writes last.ckpt only when a top-k checkpoint is saved at the same step:
    # after an epoch that is not a new best, last.ckpt would still hold the best state and
    # `--ckpt_path last` would resume from there. Refresh it at every save point.
    def on_validation_end(self, trainer, pl_module) -> None:
        super().on_validation_end(trainer, pl_module)
        if not self._should_save_on_train_epoch_end(trainer):
            self._refresh_last(trainer)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        if self._should_save_on_train_epoch_end(trainer):
            self._refresh_last(trainer)

    def _refresh_last(self, trainer) -> None:
        if self.save_last and not self._should_skip_saving_checkpoint(trainer):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
