"""Lightning callbacks of dcpi-depth: checkpoints, graceful interrupts and the test evaluation.

Only public Lightning API is used: ``ModelCheckpoint``'s constructor options and its hooks,
``Trainer.save_checkpoint`` and public trainer attributes.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import Callback, ModelCheckpoint

log = logging.getLogger(__name__)


class DCPICheckpoint(ModelCheckpoint):
    """The best checkpoint on the validation metric, weights only, plus a complete ``last.ckpt``.

    * **best** (this ``ModelCheckpoint``): the module's ``checkpoint_monitor`` if it names one
      (``dcpi.flow.FlowTraining``: ``val/epe``); else ``val/abs_rel`` (median-scaled, lower is better) when
      the validation set has GT depth (the DataModule's ``val_has_depth_gt`` is True), otherwise
      the validation photometric loss ``val/photometric``. It holds the weights and the
      hyper-parameters only (``save_weights_only``): what ``test``/``predict``/``export`` need.
    * **last** (a second ``ModelCheckpoint`` with ``monitor=None, save_top_k=1``, driven by this
      one's hooks): ``last.ckpt`` with the optimizer, LR-scheduler, loop and data-loader state,
      rewritten at every save point (every validation, or every ``every_n_train_steps`` steps,
      then named ``last-steps.ckpt``), so ``--ckpt_path last`` always resumes from the newest
      state. (Lightning 2.6's ``save_last`` alone writes ``last.ckpt`` only when a new best is
      saved at the same step.)

    Args:
        monitor: ``"auto"`` (the rule above) or an explicit logged metric.
        save_top_k: how many best checkpoints to keep (0: none, only ``last``).
        save_last: also keep the complete ``last`` checkpoint.
        every_n_train_steps: checkpoint every N training steps instead of at validation end.
        dirpath, filename: as in ``ModelCheckpoint`` (filename of the best checkpoint).
        save_weights_only: the best checkpoint holds the weights only (``last`` is always complete).
    """

    def __init__(self, monitor: str = "auto", save_top_k: int = 1, save_last: bool = True,
                 every_n_train_steps: int | None = None, dirpath: str | None = None,
                 filename: str | None = None, save_weights_only: bool = True) -> None:
        self._auto = monitor == "auto"
        super().__init__(dirpath=dirpath, filename=filename, monitor=None if self._auto else monitor, mode="min",
                         save_top_k=save_top_k, save_last=False, save_weights_only=save_weights_only,
                         every_n_train_steps=every_n_train_steps, auto_insert_metric_name=False)
        self.last: ModelCheckpoint | None = None
        if save_last:
            self.last = ModelCheckpoint(
                dirpath=dirpath, filename="last" if not every_n_train_steps else "last-steps", monitor=None,
                save_top_k=1, every_n_train_steps=every_n_train_steps,
                enable_version_counter=False)

    @property
    def last_path(self) -> str | None:
        """The newest complete checkpoint this callback wrote (empty before the first save)."""
        return self.last.best_model_path if self.last is not None else None

    def setup(self, trainer, pl_module, stage: str) -> None:
        dm = trainer.datamodule
        if self._auto and getattr(dm, "has_val_set", None) is False:
            # no validation set: nothing val/... is logged, so there is no best; last.ckpt only
            self.monitor, self.save_top_k = None, 0
            log.info("DCPICheckpoint: no validation set, keeping last.ckpt only")
        elif self._auto and self.monitor is None and getattr(pl_module, "checkpoint_monitor", None):
            # a module that names its own validation metric (dcpi.flow.FlowTraining: val/epe)
            self.monitor = pl_module.checkpoint_monitor
            if self.filename is None:
                self.filename = "epoch{epoch:03d}-step{step}-" + self.monitor.split("/")[-1] + "{" + self.monitor + ":.4f}"
            log.info("DCPICheckpoint monitors %s", self.monitor)
        elif self._auto and self.monitor is None:
            has_gt = bool(getattr(dm, "val_has_depth_gt", False))
            self.monitor = "val/abs_rel" if has_gt else "val/photometric"
            if self.filename is None:
                metric = "absrel{val/abs_rel:.4f}" if has_gt else "photo{val/photometric:.4f}"
                self.filename = "epoch{epoch:03d}-step{step}-" + metric
            log.info("DCPICheckpoint monitors %s", self.monitor)
        super().setup(trainer, pl_module, stage)
        if self.last is not None:
            self.last.setup(trainer, pl_module, stage)

    # the second instance runs on this one's hooks (it is not in the Trainer's callback list,
    # so that `--trainer.callbacks` and `trainer.checkpoint_callback` see one object)
    def on_train_start(self, trainer, pl_module) -> None:
        super().on_train_start(trainer, pl_module)
        if self.last is not None:
            self.last.on_train_start(trainer, pl_module)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        if self.last is not None:
            self.last.on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        if self.last is not None:
            self.last.on_train_epoch_end(trainer, pl_module)

    def on_validation_end(self, trainer, pl_module) -> None:
        super().on_validation_end(trainer, pl_module)
        if self.last is not None:
            self.last.on_validation_end(trainer, pl_module)

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        if self.last is not None:
            state["last"] = self.last.state_dict()
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state = dict(state_dict)
        last = state.pop("last", None)
        super().load_state_dict(state)
        if self.last is not None and last is not None:
            self.last.load_state_dict(last)


class TrainingInterrupted(Exception):
    """Raised after SIGINT/SIGTERM once training has stopped at a step boundary.

    ``checkpoint`` is the complete checkpoint written at that point (None when none could be).
    """

    def __init__(self, signum: int, checkpoint: str | None, step: int, epoch: int) -> None:
        self.signum, self.checkpoint, self.step, self.epoch = signum, checkpoint, step, epoch
        name = signal.Signals(signum).name
        where = f"saved {checkpoint}" if checkpoint else "no checkpoint saved"
        super().__init__(f"{name} received: training stopped in epoch {epoch + 1} (counting from 1), at global step "
                         f"{step}; {where}")


class GracefulInterrupt(Callback):
    """SIGINT (Ctrl-C) and SIGTERM during ``fit`` stop training at the end of the current step.

    The first signal is noted; when the running training step has finished, a complete,
    resumable checkpoint is written (``last.ckpt`` in the checkpoint folder) and
    :class:`TrainingInterrupted` is raised, which the CLI turns into a "resume with" line and a
    non-zero exit (128 + signal number). A signal during validation takes effect after the
    validation. A second signal stops at once (SIGINT: ``KeyboardInterrupt``). Under DDP the
    ranks agree on the stop (one all-reduce of a flag per step).
    """

    def __init__(self) -> None:
        super().__init__()
        self.signum: int | None = None
        self.checkpoint: str | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.signum is not None:  # the second one: stop now
            self._restore()
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        self.signum = signum
        print(f"\n{signal.Signals(signum).name} received: stopping after this training step and saving a resumable "
              "checkpoint (send it again to stop at once)", file=sys.stderr, flush=True)

    def _install(self) -> None:
        if self._previous or threading.current_thread() is not threading.main_thread():
            return
        for s in (signal.SIGINT, signal.SIGTERM):
            self._previous[s] = signal.getsignal(s)
            signal.signal(s, self._handler)

    def _restore(self) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        self._previous = {}

    def on_train_start(self, trainer, pl_module) -> None:
        # a SIGTERM during data preparation or the sanity check went to Lightning's own handler
        if trainer.received_sigterm and self.signum is None:
            self.signum = signal.SIGTERM
        self._install()

    def _stop_requested(self, trainer) -> bool:
        flag = self.signum is not None
        if trainer.world_size > 1:
            flag = trainer.strategy.reduce_boolean_decision(flag, all=False)
            if flag and self.signum is None:
                self.signum = signal.SIGTERM
        return flag

    def checkpoint_path(self, trainer) -> Path:
        for cb in trainer.checkpoint_callbacks:
            if isinstance(cb, DCPICheckpoint) and cb.last is not None and cb.dirpath:
                return Path(cb.dirpath) / "last.ckpt"
        for cb in trainer.checkpoint_callbacks:
            if getattr(cb, "dirpath", None):
                return Path(cb.dirpath) / "last.ckpt"
        return Path(trainer.default_root_dir) / "checkpoints" / "last.ckpt"

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if not self._stop_requested(trainer):
            return
        self.stop(trainer)

    def stop(self, trainer) -> None:
        """Write the resumable checkpoint (unless fast_dev_run) and raise TrainingInterrupted."""
        self._restore()
        path = None
        if not trainer.fast_dev_run and trainer.global_step > 0:
            path = self.checkpoint_path(trainer)
            trainer.save_checkpoint(str(path))  # complete (optimizer state too): resumable
            self.checkpoint = str(path)
        raise TrainingInterrupted(self.signum or signal.SIGTERM, self.checkpoint, trainer.global_step,
                                  trainer.current_epoch)

    def on_train_end(self, trainer, pl_module) -> None:
        self._restore()

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        self._restore()

    def teardown(self, trainer, pl_module, stage: str) -> None:
        self._restore()


#: what a run folder holds before its first training step: the saved config and the logger's
#: opening records (TensorBoard's event file with the hyper-parameters, the CSV logger's files)
_OPENING_FILES = ("config.yaml", "hparams.yaml", "metrics.csv")


class DiscardEmptyRun(Callback):
    """A ``fit`` that fails before its first training step leaves no run folder behind.

    The loggers make ``<save_dir>/<name>/version_N/`` as the run sets up, before the data are
    read; a failure there (missing data, a bad config value found in ``setup``) used to leave an
    empty ``version_N`` that the next run numbered around and ``--ckpt_path best`` found first.
    ``run_dir`` and the folders above it that did not exist when the fit began (``new``) are
    removed on an exception, but only while no training step has run and the folder holds only
    the files a run writes as it opens (:data:`_OPENING_FILES`, TensorBoard event files): a
    failure after training began keeps every file (its curves, its checkpoints)."""

    def __init__(self, run_dir: str | os.PathLike, new: list[str]) -> None:
        super().__init__()
        self.run_dir, self.new = Path(run_dir), [Path(p) for p in new]

    @staticmethod
    def only_opening_files(folder: Path) -> bool:
        for p in folder.rglob("*"):
            if p.is_file() and not (p.name in _OPENING_FILES or p.name.startswith("events.out.tfevents.")):
                return False
        return True

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        import shutil

        if trainer.global_step > 0 or not trainer.is_global_zero or self.run_dir not in self.new:
            return
        if self.run_dir.is_dir() and not self.only_opening_files(self.run_dir):
            return
        shutil.rmtree(self.run_dir, ignore_errors=True)
        for folder in sorted(self.new, key=lambda p: len(p.parts), reverse=True):
            if folder != self.run_dir and folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        log.info("the failed fit made no training step: its run folder %s is removed", self.run_dir)


class DepthTestEvaluation(Callback):
    """Scores ``test`` with :class:`dcpi.eval.DepthEvaluator`: the model's ``test_step`` returns
    the scaled disparity of a batch (docs/batch.md, test samples), this callback accumulates the
    per-image records, gathers them from every DDP rank (one record per dataset index: the
    DistributedSampler pads the last shard with repeated samples), logs ``test/<region>/<metric>``,
    prints the table and writes the reports (metrics JSON/CSV/LaTeX, qualitative grid) into the
    run folder (not under ``fast_dev_run``). ``DCPIDepth.configure_callbacks`` adds it.

    Args:
        protocol: evaluation protocol name (``dcpi.eval``); ``None`` asks the DataModule
            (its ``eval_protocol``), else ``kitti_eigen``.
        num_vis: test images kept for the qualitative grid.
    """

    def __init__(self, protocol: str | None = None, num_vis: int = 8) -> None:
        super().__init__()
        self.protocol, self.num_vis = protocol, int(num_vis)
        self.evaluator = None
        self.results: dict[str, Any] | None = None

    def on_test_epoch_start(self, trainer, pl_module) -> None:
        from dcpi.eval.evaluate import DepthEvaluator

        name = self.protocol
        if name is None:
            name = getattr(trainer.datamodule, "eval_protocol", None) or "kitti_eigen"
        self.evaluator = DepthEvaluator(name, pred_kind="disp", num_vis=self.num_vis)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        import torch

        if outputs is None:
            raise RuntimeError("DepthTestEvaluation: test_step returned nothing (it must return the scaled disparity)")
        self.evaluator.update(outputs.detach().float().cpu(),
                              {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in batch.items()})

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        from dcpi.eval.report import format_report

        ev = self.evaluator
        if trainer.world_size > 1:
            import torch.distributed as dist

            gathered: list = [None] * trainer.world_size
            dist.all_gather_object(gathered, ev.records)
            ev.records = [r for part in gathered for r in part]
            ev.dedupe()
        self.results = results = ev.compute()
        for region, metrics in results.get("regions", {}).items():
            for k, v in metrics.items():
                if isinstance(v, (int, float)):
                    pl_module.log(f"test/{region}/{k}", float(v), rank_zero_only=True)
        out_dir = trainer.log_dir or trainer.default_root_dir  # a broadcast under DDP: every rank
        if trainer.is_global_zero:
            print(format_report(results))
            if not trainer.fast_dev_run:  # a smoke run prints the table but writes no reports
                paths = ev.write(out_dir, results)
                print("reports:", ", ".join(str(p) for p in paths.values()))
