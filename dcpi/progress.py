"""Progress that reaches a log file: one plain line every N training steps.

``LineProgress`` is used by :mod:`dcpi.cli` when stdout is not a terminal (output redirected,
``nohup``, CI, a cluster job); on a terminal the rich progress bar is kept. A line reads::

    epoch 2/6  step 40/60  global 160/360  loss 0.0821  1.93 it/s  ETA 0:01:42

``loss`` is the mean training loss of the steps since the previous line, ``it/s`` their rate
and ``ETA`` the remaining training steps of the run at that rate (validation not included).
After every validation one line gives its metrics.
"""
from __future__ import annotations

import math
import sys
import time
from datetime import timedelta
from typing import Any

import torch
from lightning.pytorch.callbacks import ProgressBar


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    return str(timedelta(seconds=int(round(seconds))))


def _loss_of(outputs: Any) -> float | None:
    if isinstance(outputs, dict):
        outputs = outputs.get("loss")
    if torch.is_tensor(outputs) and outputs.numel() == 1:
        return float(outputs.detach())
    if isinstance(outputs, (int, float)):
        return float(outputs)
    return None


class LineProgress(ProgressBar):
    """Plain-text progress, one line every ``every_n_steps`` training steps.

    Args:
        every_n_steps: line interval; ``None`` takes the Trainer's ``log_every_n_steps``.
        stream: where to write (default ``sys.stdout``, flushed after every line).
    """

    def __init__(self, every_n_steps: int | None = None, stream=None) -> None:
        super().__init__()
        self.every_n_steps = every_n_steps
        self._stream = stream
        self._enabled = True
        self._losses: list[float] = []
        self._t_last = 0.0
        self._steps_last = 0

    # ProgressBar interface
    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    @property
    def is_enabled(self) -> bool:
        return self._enabled

    def _print(self, trainer, text: str) -> None:
        if not self._enabled or not trainer.is_global_zero:
            return
        stream = self._stream or sys.stdout
        print(text, file=stream, flush=True)

    def _interval(self, trainer) -> int:
        n = self.every_n_steps if self.every_n_steps is not None else getattr(trainer, "log_every_n_steps", 50)
        return max(1, int(n or 1))

    def on_train_start(self, trainer, pl_module) -> None:
        self._t_last, self._steps_last, self._losses = time.perf_counter(), trainer.global_step, []

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        # validation time is not counted in it/s
        self._t_last, self._steps_last = time.perf_counter(), trainer.global_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loss = _loss_of(outputs)
        if loss is not None:
            self._losses.append(loss)
        per_epoch = self.total_train_batches
        last_of_epoch = isinstance(per_epoch, (int, float)) and math.isfinite(per_epoch) and batch_idx + 1 >= per_epoch
        if trainer.global_step % self._interval(trainer) and not last_of_epoch:
            return
        now = time.perf_counter()
        steps = trainer.global_step - self._steps_last
        rate = steps / (now - self._t_last) if steps > 0 and now > self._t_last else float("nan")
        total = trainer.estimated_stepping_batches
        remaining = (total - trainer.global_step) / rate if math.isfinite(total) and rate > 0 else float("nan")
        max_epochs = trainer.max_epochs if trainer.max_epochs not in (None, -1) else "?"
        epoch_total = int(per_epoch) if isinstance(per_epoch, (int, float)) and math.isfinite(per_epoch) else "?"
        total_s = str(int(total)) if math.isfinite(total) else "?"
        mean = sum(self._losses) / len(self._losses) if self._losses else float("nan")
        self._print(trainer, f"epoch {trainer.current_epoch + 1}/{max_epochs}  step {batch_idx + 1}/{epoch_total}  "
                             f"global {trainer.global_step}/{total_s}  loss {mean:.4f}  {rate:.2f} it/s  "
                             f"ETA {_fmt_eta(remaining)}")
        self._t_last, self._steps_last, self._losses = now, trainer.global_step, []

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking:
            return
        vals = {k: float(v) for k, v in trainer.callback_metrics.items()
                if k.startswith("val") and torch.is_tensor(v) and v.numel() == 1}
        keys = [k for k in ("val/loss", "val/photometric", "val/abs_rel") if k in vals]
        text = "  ".join(f"{k} {vals[k]:.4f}" for k in keys) or "no metrics"
        self._print(trainer, f"epoch {trainer.current_epoch + 1} validation: {text}")
        # the next training steps are timed from here
        self._t_last = time.perf_counter()
