"""The DataModule base shared by every dataset's DataModule (:mod:`dcpi.data.datamodules`).

:class:`DataModuleBase` builds the datasets per stage, runs the optional data check and makes
the loaders: the resumable training loader (:mod:`dcpi.data.sampling`) and the evaluation
loaders, whose test / predict batches go through :class:`GTSizeCollate`.
"""
from __future__ import annotations

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch.utils.data import DataLoader, Dataset, default_collate

from .base import SequenceDataset
from .io import DatasetError
from .sampling import EpochSampler, KeyedAugment, ResumableLoader, train_seed, worker_context, worker_init_fn

__all__ = ["DataModuleBase", "GTSizeCollate"]


class GTSizeCollate:
    """Torch's default collate for test samples, after checking that every map of the batch
    (``depth_gt``, masks) has one size; otherwise a DatasetError naming the samples and sizes."""

    def __init__(self, ds: SequenceDataset) -> None:
        self.ds = ds

    def __call__(self, samples: list) -> dict:
        for key in ("depth_gt", "eval_mask", "dynamic_mask"):
            shapes = [tuple(s[key].shape[-2:]) for s in samples if key in s]
            if len(set(shapes)) > 1:
                rows = [f"{self.ds.describe(int(s['index']))}: {h}x{w}" for s, (h, w) in zip(samples, shapes, strict=True)]
                raise DatasetError(
                    f"{key} maps of different sizes in one test batch (HxW):\n  " + "\n  ".join(rows)
                    + "\nuse test_batch_size: 1 (the default) for test sets whose GT sizes differ",
                    self.ds.sample_paths(int(samples[0]["index"]))[-1],
                )
        return default_collate(samples)


class DataModuleBase(L.LightningDataModule):
    """Loader plumbing shared by the DataModules (not meant to be used directly).

    Class attributes read by the rest of the framework:
    ``eval_protocol`` names the test protocol in ``dcpi.eval`` (``DCPIDepth`` uses it unless its
    own ``eval_protocol`` is set); ``val_has_depth_gt`` says whether validation batches carry
    ``depth_gt`` (``DCPICheckpoint`` then monitors ``val/abs_rel``); ``has_val_set`` is None
    until ``setup("fit")`` / ``setup("validate")``, then whether there is a validation set (when
    False, nothing ``val/...`` is ever logged, and ``val_has_depth_gt`` is False).
    """

    eval_protocol: str | None = None
    val_has_depth_gt: bool = False
    has_val_set: bool | None = None

    data_root: str
    train_set: Dataset | None
    val_set: Dataset | None
    test_set: Dataset | None

    def __init__(
        self,
        batch_size: int,
        val_batch_size: int | None,
        test_batch_size: int,
        num_workers: int,
        seed: int | None,
        pin_memory: bool,
        check: bool = False,
    ):
        super().__init__()
        self.check = bool(check)
        self._checked: set = set()
        self.val_off_reason: str | None = None
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size) if val_batch_size is not None else self.batch_size
        self.test_batch_size = int(test_batch_size)
        self.num_workers = int(num_workers)
        self.seed = seed
        self.pin_memory = bool(pin_memory)
        self.train_set = self.val_set = self.test_set = None
        self._train_seed: int | None = None  # the seed of the last training loader built
        self._resumed_seed: int | None = None  # the seed restored from a checkpoint

    def state_dict(self) -> dict:
        """Stored in checkpoints by Lightning: the training loader's seed."""
        return {"train_seed": self._train_seed} if self._train_seed is not None else {}

    def load_state_dict(self, state_dict: dict) -> None:
        if state_dict.get("train_seed") is not None:
            self._resumed_seed = int(state_dict["train_seed"])

    # subclasses build the datasets
    def make_dataset(self, split: str) -> Dataset | None:  # pragma: no cover - abstract
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        if self.check:
            self._run_check(stage)
        if stage in (None, "fit"):
            if self.train_set is None:
                self.train_set = self.make_dataset("train")
        if stage in (None, "fit", "validate"):
            if self.val_set is None and self.has_val_set is None:
                self.val_set = self.make_dataset("val")
                self.has_val_set = self.val_set is not None
                if not self.has_val_set:
                    self.val_has_depth_gt = False
                    rank_zero_warn(
                        f"{self.val_off_reason or 'no validation set'}: validation is switched off "
                        "(no val/... metric is logged)",
                        category=UserWarning,
                    )
        if stage in (None, "test", "predict"):
            if self.test_set is None:
                self.test_set = self.make_dataset("test")

    def _run_check(self, stage: str | None) -> None:
        """``check=True``: read every file of the stage first, raise all problems at once."""
        from .check import check_data, raise_problems

        stages = ("fit", "test") if stage is None else (stage,)
        todo = tuple(s for s in stages if s not in self._checked)
        if not todo:
            return
        problems = check_data(self, stages=todo, num_workers=max(1, self.num_workers))
        self._checked.update(todo)
        raise_problems(problems, f"{type(self).__name__} ({', '.join(todo)})")

    def _loader_kwargs(self) -> dict:
        return dict(
            num_workers=self.num_workers,
            pin_memory=self.pin_memory and torch.cuda.is_available(),
            persistent_workers=self.num_workers > 0,
            # Workers are started by a clean server process, not forked from this one: a fork
            # inherits OpenCV's and OpenMP's thread pools mid-state (the DIS prior runs OpenCV
            # threads here), which deadlocked forked workers in cv2 calls.
            multiprocessing_context=worker_context() if self.num_workers > 0 else None,
            worker_init_fn=worker_init_fn,
        )

    def _loader(self, ds: Dataset, batch_size: int, collate=None) -> DataLoader:
        """An evaluation loader: dataset order, every sample."""
        return DataLoader(ds, batch_size=batch_size, shuffle=False, drop_last=False, collate_fn=collate,
                          **self._loader_kwargs())

    def _need(self, attr: str, stage: str) -> Dataset:
        ds = getattr(self, attr)
        if ds is None:
            self.setup(stage)
            ds = getattr(self, attr)
        if ds is None:
            raise RuntimeError(f"{type(self).__name__} has no {attr.replace('_set', '')} dataset")
        return ds

    def train_dataloader(self) -> DataLoader:
        # order and augmentation are functions of (seed, epoch, index) and the loader is
        # checkpointed: a resumed run (also mid-epoch) sees the batches of an uninterrupted one
        ds = self._need("train_set", "fit")
        # a resumed run keeps the seed of its checkpoint (load_state_dict), also when Lightning
        # rebuilds the loader (reload_dataloaders_every_n_epochs)
        seed = self._resumed_seed if self._resumed_seed is not None else train_seed(self.seed)
        self._train_seed = seed
        trainer = self.trainer  # None outside a Trainer: one replica, or the process group's
        replicas = dict(num_replicas=trainer.world_size, rank=trainer.global_rank) if trainer is not None else {}
        return ResumableLoader(
            KeyedAugment(ds, seed), batch_size=self.batch_size, sampler=EpochSampler(ds, seed, **replicas),
            drop_last=len(ds) >= self.batch_size, **self._loader_kwargs(),
            # the DataLoader draws its worker base seed from this generator, not the global RNG
            generator=torch.Generator().manual_seed(seed),
        )

    def val_dataloader(self):
        if self.val_set is None:
            self.setup("validate")
        if self.val_set is None:
            return []
        return self._loader(self.val_set, self.val_batch_size)

    def test_dataloader(self) -> DataLoader:
        ds = self._need("test_set", "test")
        return self._loader(ds, self.test_batch_size, GTSizeCollate(ds))

    def predict_dataloader(self) -> DataLoader:
        ds = self._need("test_set", "predict")
        return self._loader(ds, self.test_batch_size, GTSizeCollate(ds))
