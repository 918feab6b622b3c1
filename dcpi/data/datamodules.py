"""LightningDataModules for every dataset (train / val / test / predict loaders).

Constructor arguments use only simple types so that ``LightningCLI`` can read them from a
config. All loaders use torch's default collate over the batch contract of ``docs/batch.md``
(test / predict: after a check that the GT maps of a batch have one size).

* train: shuffled, ``drop_last=True`` (as Monodepth2), augmentation on.
* val: the validation snippets (no augmentation, ``frames_aug == frames``); no val loader if the
  dataset has no validation list (a warning says so once; ``has_val_set`` is then False and
  ``val_has_depth_gt`` False).
* test / predict: the test split with GT at its own resolution. ``test_batch_size`` defaults
  to 1 because GT sizes may differ between images (KITTI dates, DDAD); larger batches work when
  all GT maps have one size (GT maps of several sizes in one batch are an error naming them).

``check=True`` runs :func:`dcpi.data.check.check_data` in ``setup``: every file the stage would
read is read first (in parallel), and all problems are raised together in one DatasetError.

Determinism and resumption: the training order and each sample's augmentation draws are
functions of (seed, epoch, index) only. The sampler is a ``DistributedSampler`` whose shuffle
depends on (seed, epoch) (one replica outside DDP; under DDP Lightning keeps it as is), and each
sample's augmentation runs under torch's RNG seeded from (seed, epoch, index), so the draws do
not depend on the worker, the process or the restart. The training loader is stateful
(``state_dict`` / ``load_state_dict``, which Lightning stores in the checkpoint): after a
mid-epoch restart it skips the batches the interrupted run had already consumed, so a resumed
run sees exactly the batches of an uninterrupted one. The seed is ``seed`` if given, else the
``seed_everything`` seed (``PL_GLOBAL_SEED``), else 0 (the default of Lightning's own
``DistributedSampler``); a resumed run keeps the seed stored in its checkpoint. The worker init
function limits OpenCV to one thread per worker and seeds numpy and ``random`` from
``torch.initial_seed()``.
"""
from __future__ import annotations

import logging
import os
import random
from pathlib import Path
from typing import Optional

import cv2
import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler
from torch.utils.data import default_collate

from .folder import FolderDataset
from .io import DatasetError
from .kitti import KittiRawDataset
from .make3d import MAKE3D_GT_SIZE, Make3DDataset

log = logging.getLogger(__name__)

__all__ = [
    "worker_init_fn",
    "KittiDataModule",
    "FolderDataModule",
    "DDADDataModule",
    "NuScenesDataModule",
    "WaymoDataModule",
    "DIMLDataModule",
    "SyntheticDataModule",
    "Make3DDataModule",
]


def _worker_context() -> str:
    import multiprocessing as mp

    return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"


def worker_init_fn(worker_id: int) -> None:
    """One OpenCV thread per worker; numpy / random seeded from the worker's torch seed."""
    cv2.setNumThreads(1)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def _train_seed(seed: Optional[int]) -> int:
    if seed is not None:
        return int(seed)
    return int(os.environ.get("PL_GLOBAL_SEED", 0))


def _mix(*keys: int) -> int:
    """A 63-bit seed from integer keys, distinct for distinct key tuples in practice (unlike
    ``seed + epoch``, where seed s at epoch e + 1 repeats seed s + 1 at epoch e)."""
    h = 0x243F6A8885A308D3
    for k in keys:
        h = ((h ^ (int(k) & 0xFFFFFFFFFFFFFFFF)) * 0x100000001B3 + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
        h ^= h >> 29
    return h & 0x7FFFFFFFFFFFFFFF


class EpochSampler(DistributedSampler):
    """The training order: a ``DistributedSampler`` (so Lightning neither replaces nor wraps it
    under DDP) whose shuffle is a function of (seed, epoch) only. It yields ``(epoch, index)``
    keys for :class:`KeyedAugment`. The replicas are ``num_replicas`` / ``rank`` if given, else
    the process group's, else one. Like torch's sampler it pads the epoch by repeating samples
    so that every rank gets ``ceil(N / replicas)``.

    :meth:`resume_at` arms a one-off skip of the first samples of one epoch (those a mid-epoch
    checkpoint had already consumed on this rank); it applies only if that epoch is the one
    being iterated, so a checkpoint written at the end of an epoch skips nothing in the next.
    ``len()`` stays the full epoch: Lightning reads it before it restores the loader state."""

    def __init__(self, dataset: Dataset, seed: int, num_replicas: Optional[int] = None,
                 rank: Optional[int] = None) -> None:
        import torch.distributed as dist

        on = dist.is_available() and dist.is_initialized()
        if num_replicas is None:
            num_replicas = dist.get_world_size() if on else 1
        if rank is None:
            rank = dist.get_rank() if on else 0
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=int(seed))
        self._resume: Optional[tuple[int, int]] = None

    def _order(self) -> list[int]:
        # torch's DistributedSampler seeds its shuffle with seed + epoch; this mixes the two
        g = torch.Generator().manual_seed(_mix(self.seed, self.epoch))
        idx = torch.randperm(len(self.dataset), generator=g).tolist()
        pad = self.total_size - len(idx)
        while pad > 0:
            idx += idx[:pad]
            pad = self.total_size - len(idx)
        return idx[: self.total_size][self.rank : self.total_size : self.num_replicas]

    def resume_at(self, epoch: int, skip: int) -> None:
        self._resume = (int(epoch), int(skip)) if skip > 0 else None

    def pending_skip(self) -> int:
        """Samples the next pass will skip."""
        return self._resume[1] if self._resume is not None and self._resume[0] == self.epoch else 0

    def __iter__(self):
        skip = self.pending_skip()
        self._resume = None
        keys = [(self.epoch, i) for i in self._order()]
        return iter(keys[skip:])


class KeyedAugment(Dataset):
    """``ds[i]`` with torch's CPU RNG (which draws the augmentation parameters, see
    ``dcpi.data.transforms``) seeded from (seed, epoch, i): the same draw in the main process or
    any worker, in any run and after a restart. The caller's CPU RNG state is restored
    afterwards; GPU generators are not touched. A plain index ``i`` (from a sampler Lightning
    put in, e.g. the sequential one of ``overfit_batches``) counts as epoch 0."""

    def __init__(self, ds: Dataset, seed: int) -> None:
        self.ds, self.seed = ds, int(seed)

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, key):
        epoch, i = (0, key) if isinstance(key, int) else key
        with torch.random.fork_rng(devices=[]):
            # torch.manual_seed would reseed the GPU generators too
            torch.default_generator.manual_seed(_mix(self.seed, epoch, i))
            return self.ds[i]


class ResumableLoader(DataLoader):
    """The training DataLoader, checkpointed by Lightning through ``state_dict`` /
    ``load_state_dict``: it counts the batches handed out in the epoch being iterated and, after
    a restart in that epoch, skips them. The count is what the training steps consumed because
    Lightning does not prefetch from a loader that has a length (``_PrefetchDataFetcher``).
    Built over a :class:`KeyedAugment` dataset with an :class:`EpochSampler`; when Lightning
    rebuilds it with a sampler of its own (``overfit_batches``) it is a plain loader that keeps
    no position."""

    def __init__(self, dataset: KeyedAugment, *args, sampler: Optional[Sampler] = None, **kwargs) -> None:
        if not isinstance(dataset, KeyedAugment):
            raise TypeError(f"ResumableLoader needs a KeyedAugment dataset, got {type(dataset).__name__}")
        super().__init__(dataset, *args, sampler=sampler, **kwargs)
        self._epoch: Optional[int] = None  # the epoch whose batches _handed_out counts
        self._handed_out = 0
        self._saved_layout = (self.batch_size, getattr(sampler, "num_replicas", 1))

    def __iter__(self):
        if not isinstance(self.sampler, EpochSampler):
            yield from super().__iter__()
            return
        # a generator: this body runs at the first next(), after Lightning's set_epoch
        self._epoch = self.sampler.epoch
        skip = self.sampler.pending_skip()
        if skip and self._saved_layout != (self.batch_size, self.sampler.num_replicas):
            # the skip is counted in batches of this rank: another batch size or world size
            # would land at another position of the epoch
            raise ValueError(
                f"cannot resume mid-epoch {self._epoch} with batch size {self.batch_size} x "
                f"{self.sampler.num_replicas} process(es): the checkpoint was written with batch size "
                f"{self._saved_layout[0]} x {self._saved_layout[1]}; resume from an end-of-epoch checkpoint "
                "or with the original settings")
        self._handed_out = skip // self.batch_size
        for batch in super().__iter__():
            self._handed_out += 1
            yield batch

    def state_dict(self) -> dict:
        if not isinstance(self.sampler, EpochSampler):
            return {"seed": self.dataset.seed, "epoch": None, "batches": 0}
        return {"seed": self.sampler.seed, "epoch": self._epoch, "batches": self._handed_out,
                "batch_size": self.batch_size, "world_size": self.sampler.num_replicas}

    def load_state_dict(self, state: dict) -> None:
        for key in ("seed", "epoch", "batches"):
            if key not in state:
                raise KeyError(f"training-loader state in the checkpoint has no '{key}' (has {sorted(state)})")
        if int(state["seed"]) != self.dataset.seed:
            log.warning("resuming with the checkpoint's data seed %s (this run's is %s)", state["seed"], self.dataset.seed)
        self.dataset.seed = int(state["seed"])
        if not isinstance(self.sampler, EpochSampler):
            return
        self.sampler.seed = self.dataset.seed
        if state["epoch"] is None or not int(state["batches"]):
            return
        self._saved_layout = (state.get("batch_size", self.batch_size), state.get("world_size", self.sampler.num_replicas))
        self.sampler.set_epoch(int(state["epoch"]))
        self.sampler.resume_at(int(state["epoch"]), int(state["batches"]) * self.batch_size)


class GTSizeCollate:
    """Torch's default collate for test samples, after checking that every map of the batch
    (``depth_gt``, masks) has one size; otherwise a DatasetError naming the samples and sizes."""

    def __init__(self, ds: Dataset) -> None:
        self.ds = ds

    def __call__(self, samples: list) -> dict:
        for key in ("depth_gt", "eval_mask", "dynamic_mask"):
            shapes = [tuple(s[key].shape[-2:]) for s in samples if key in s]
            if len(set(shapes)) > 1:
                describe = getattr(self.ds, "describe", lambda i: f"sample {i}")
                rows = [f"{describe(int(s['index']))}: {h}x{w}" for s, (h, w) in zip(samples, shapes)]
                raise DatasetError(
                    f"{key} maps of different sizes in one test batch (HxW):\n  " + "\n  ".join(rows)
                    + "\nuse test_batch_size: 1 (the default) for test sets whose GT sizes differ",
                    self.ds.sample_paths(int(samples[0]["index"]))[-1] if hasattr(self.ds, "sample_paths") else None,
                )
        return default_collate(samples)


class _DataModuleBase(L.LightningDataModule):
    """Loader plumbing shared by the DataModules (not meant to be used directly).

    Class attributes read by the rest of the framework:
    ``eval_protocol`` names the test protocol in ``dcpi.eval`` (``DCPIDepth`` uses it unless its
    own ``eval_protocol`` is set); ``val_has_depth_gt`` says whether validation batches carry
    ``depth_gt`` (``DCPICheckpoint`` then monitors ``val/abs_rel``); ``has_val_set`` is None
    until ``setup("fit")`` / ``setup("validate")``, then whether there is a validation set (when
    False, nothing ``val/...`` is ever logged, and ``val_has_depth_gt`` is False).
    """

    eval_protocol: Optional[str] = None
    val_has_depth_gt: bool = False
    has_val_set: Optional[bool] = None

    train_set: Optional[Dataset]
    val_set: Optional[Dataset]
    test_set: Optional[Dataset]

    def __init__(
        self,
        batch_size: int,
        val_batch_size: Optional[int],
        test_batch_size: int,
        num_workers: int,
        seed: Optional[int],
        pin_memory: bool,
        check: bool = False,
    ):
        super().__init__()
        self.check = bool(check)
        self._checked: set = set()
        self._val_off_reason: Optional[str] = None
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size) if val_batch_size is not None else self.batch_size
        self.test_batch_size = int(test_batch_size)
        self.num_workers = int(num_workers)
        self.seed = seed
        self.pin_memory = bool(pin_memory)
        self.train_set = self.val_set = self.test_set = None
        self._train_seed: Optional[int] = None  # the seed of the last training loader built
        self._resumed_seed: Optional[int] = None  # the seed restored from a checkpoint

    def state_dict(self) -> dict:
        """Stored in checkpoints by Lightning: the training loader's seed."""
        return {"train_seed": self._train_seed} if self._train_seed is not None else {}

    def load_state_dict(self, state_dict: dict) -> None:
        if state_dict.get("train_seed") is not None:
            self._resumed_seed = int(state_dict["train_seed"])

    # subclasses build the datasets
    def _make(self, split: str) -> Optional[Dataset]:  # pragma: no cover - abstract
        raise NotImplementedError

    def setup(self, stage: Optional[str] = None) -> None:
        if self.check:
            self._run_check(stage)
        if stage in (None, "fit"):
            if self.train_set is None:
                self.train_set = self._make("train")
        if stage in (None, "fit", "validate"):
            if self.val_set is None and self.has_val_set is None:
                self.val_set = self._make("val")
                self.has_val_set = self.val_set is not None
                if not self.has_val_set:
                    self.val_has_depth_gt = False
                    rank_zero_warn(
                        f"{self._val_off_reason or 'no validation set'}: validation is switched off "
                        "(no val/... metric is logged)",
                        category=UserWarning,
                    )
        if stage in (None, "test", "predict"):
            if self.test_set is None:
                self.test_set = self._make("test")

    def _run_check(self, stage: Optional[str]) -> None:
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
            multiprocessing_context=_worker_context() if self.num_workers > 0 else None,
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
        seed = self._resumed_seed if self._resumed_seed is not None else _train_seed(self.seed)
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


# ---------------------------------------------------------------------------------------------
# KITTI raw
# ---------------------------------------------------------------------------------------------
class KittiDataModule(_DataModuleBase):
    """KITTI raw (Monodepth2 layout).

    Args:
        data_root: KITTI raw root.
        split_dir: folder with ``train_files.txt`` / ``val_files.txt`` (e.g. ``splits/eigen_zhou``).
        test_split_dir: folder with ``test_files.txt`` (e.g. ``splits/eigen`` or
            ``splits/eigen_benchmark``); default ``split_dir`` if it has one.
        test_gt: ``"auto"`` | ``"velodyne"`` | ``"benchmark"`` | ``"npz"`` (see
            :class:`~dcpi.data.kitti.KittiRawDataset`).
        gt_depths_path: exported ``gt_depths.npz`` (``python -m dcpi.data.kitti export-gt``).
        check: read every file of the stage in ``setup`` first and raise all problems at once
            (:func:`dcpi.data.check.check_data`).
    """

    eval_protocol = "kitti_eigen"

    def __init__(
        self,
        data_root: str,
        split_dir: str,
        height: int = 192,
        width: int = 640,
        frame_ids: list[int] = [0, -1, 1],  # noqa: B006 - read-only, LightningCLI-friendly
        stride: int = 1,
        num_scales: int = 4,
        batch_size: int = 12,
        val_batch_size: Optional[int] = None,
        test_batch_size: int = 1,
        num_workers: int = 4,
        test_split_dir: Optional[str] = None,
        test_gt: str = "auto",
        gt_depths_path: Optional[str] = None,
        img_ext: str = "auto",
        flip_p: float = 0.5,
        jitter_p: float = 0.5,
        allow_missing_neighbors: bool = False,
        seed: Optional[int] = None,
        pin_memory: bool = True,
        check: bool = False,
    ):
        super().__init__(batch_size, val_batch_size, test_batch_size, num_workers, seed, pin_memory, check)
        self.save_hyperparameters()
        self.data_root = data_root
        self.height, self.width = int(height), int(width)
        self.split_dir = Path(split_dir)
        self.test_split_dir = Path(test_split_dir) if test_split_dir else None
        self.ds_kwargs = dict(
            height=height, width=width, frame_ids=list(frame_ids), stride=stride, num_scales=num_scales,
            img_ext=img_ext, flip_p=flip_p, jitter_p=jitter_p, allow_missing_neighbors=allow_missing_neighbors,
        )
        self.test_gt = test_gt
        bench = test_gt == "benchmark" or "eigen_benchmark" in str(test_split_dir or split_dir)
        self.eval_protocol = "kitti_eigen_benchmark" if bench else "kitti_eigen"
        self.gt_depths_path = gt_depths_path

    def _make(self, split: str) -> Optional[Dataset]:
        if split == "train":
            return KittiRawDataset(self.data_root, str(self.split_dir / "train_files.txt"), "train", **self.ds_kwargs)
        if split == "val":
            f = self.split_dir / "val_files.txt"
            if not f.is_file():
                self._val_off_reason = f"no {f}"
                return None
            return KittiRawDataset(self.data_root, str(f), "val", **self.ds_kwargs)
        d = self.test_split_dir or self.split_dir
        return KittiRawDataset(
            self.data_root, str(d / "test_files.txt"), "test", gt=self.test_gt, gt_depths_path=self.gt_depths_path,
            **self.ds_kwargs,
        )


# ---------------------------------------------------------------------------------------------
# Preprocessed folder format
# ---------------------------------------------------------------------------------------------
class FolderDataModule(_DataModuleBase):
    """The preprocessed folder format (SC-Depth / official DCPI); see :mod:`dcpi.data.folder`.

    Args:
        data_root: dataset root (``training/``, ``testing/``, ``train.txt``, ``val.txt``).
        train_split, val_split, test_split: optional split files (otherwise the scene lists /
            all of ``testing/color``); validation is disabled if neither ``val_split`` nor a
            ``val.txt`` exists.
        gt_format: ``"npy"`` | ``"sparse_npz"`` | ``"points"``.
        gt_size: (H, W) of the GT (required for ``"points"``).
        pseudo_depth: per-scene pseudo-depth folder name (e.g. ``"leres_depth"``).
        load_gt_extras: GT depth / flow / pose / dynamic mask for train/val (synthetic set).
        test_intrinsics: normalised ``[fx/W, fy/H, cx/W, cy/H]`` for test images without cam files.
        allow_missing_neighbors: see :class:`~dcpi.data.folder.FolderDataset` (missing frames).
        check: read every file of the stage in ``setup`` first and raise all problems at once
            (:func:`dcpi.data.check.check_data`).
    """

    def __init__(
        self,
        data_root: str,
        height: int = 192,
        width: int = 640,
        frame_ids: list[int] = [0, -1, 1],  # noqa: B006
        stride: int = 1,
        num_scales: int = 4,
        batch_size: int = 12,
        val_batch_size: Optional[int] = None,
        test_batch_size: int = 1,
        num_workers: int = 4,
        train_split: Optional[str] = None,
        val_split: Optional[str] = None,
        test_split: Optional[str] = None,
        gt_format: str = "npy",
        gt_size: Optional[tuple[int, int]] = None,
        pseudo_depth: Optional[str] = None,
        use_frame_index: bool = True,
        load_gt_extras: bool = False,
        load_test_masks: bool = True,
        test_intrinsics: Optional[list[float]] = None,
        flip_p: float = 0.5,
        jitter_p: float = 0.5,
        allow_missing_neighbors: bool = False,
        seed: Optional[int] = None,
        pin_memory: bool = True,
        check: bool = False,
    ):
        super().__init__(batch_size, val_batch_size, test_batch_size, num_workers, seed, pin_memory, check)
        self.save_hyperparameters()
        self.data_root = data_root
        self.height, self.width = height, width
        self.train_split, self.val_split, self.test_split = train_split, val_split, test_split
        self.ds_kwargs = dict(
            frame_ids=list(frame_ids), stride=stride, num_scales=num_scales, gt_format=gt_format,
            gt_size=tuple(gt_size) if gt_size is not None else None, pseudo_depth=pseudo_depth,
            use_frame_index=use_frame_index, load_gt_extras=load_gt_extras, load_test_masks=load_test_masks,
            test_intrinsics=test_intrinsics, flip_p=flip_p, jitter_p=jitter_p,
            allow_missing_neighbors=allow_missing_neighbors,
        )
        self.val_has_depth_gt = bool(load_gt_extras)

    def _size(self) -> tuple[int, int]:
        return int(self.height), int(self.width)

    def _make(self, split: str) -> Optional[Dataset]:
        root = Path(self.data_root)
        split_file = {"train": self.train_split, "val": self.val_split, "test": self.test_split}[split]
        if split == "val" and split_file is None:
            lists = [p for p in (root / "val.txt", root / "training" / "val.txt") if p.is_file()]
            if not lists:
                self._val_off_reason = f"no val.txt in {root} (nor in {root / 'training'})"
                return None
            from .io import read_text_file

            if not read_text_file(lists[0], "scene list").strip():
                self._val_off_reason = f"empty scene list {lists[0]}"
                return None
        h, w = self._size()
        return FolderDataset(self.data_root, split, h, w, split_file=split_file, **self.ds_kwargs)


class DDADDataModule(FolderDataModule):
    """DDAD (preprocessed): 384x640, sparse ``.npz`` test GT at its own resolution."""

    eval_protocol = "ddad"

    def __init__(
        self,
        data_root: str,
        height: int = 384,
        width: int = 640,
        gt_format: str = "sparse_npz",
        gt_size: Optional[tuple[int, int]] = None,
        **kwargs,
    ):
        super().__init__(data_root, height=height, width=width, gt_format=gt_format, gt_size=gt_size, **kwargs)


class NuScenesDataModule(FolderDataModule):
    """nuScenes (preprocessed): 288x512, point-list test GT at 1600x900 (gt_size = (900, 1600))."""

    eval_protocol = "nuscenes"

    def __init__(
        self,
        data_root: str,
        height: int = 288,
        width: int = 512,
        gt_format: str = "points",
        gt_size: Optional[tuple[int, int]] = (900, 1600),
        **kwargs,
    ):
        super().__init__(data_root, height=height, width=width, gt_format=gt_format, gt_size=gt_size, **kwargs)


class WaymoDataModule(FolderDataModule):
    """Waymo (preprocessed): 320x480, point-list test GT at 1920x1280 (gt_size = (1280, 1920))."""

    eval_protocol = "waymo"

    def __init__(
        self,
        data_root: str,
        height: int = 320,
        width: int = 480,
        gt_format: str = "points",
        gt_size: Optional[tuple[int, int]] = (1280, 1920),
        **kwargs,
    ):
        super().__init__(data_root, height=height, width=width, gt_format=gt_format, gt_size=gt_size, **kwargs)


class DIMLDataModule(FolderDataModule):
    """DIML (zero-shot test set): dense ``.npy`` GT, network input 192x640 (the KITTI models')."""

    eval_protocol = "diml"

    def __init__(
        self,
        data_root: str,
        height: int = 192,
        width: int = 640,
        gt_format: str = "npy",
        gt_size: Optional[tuple[int, int]] = None,
        **kwargs,
    ):
        super().__init__(data_root, height=height, width=width, gt_format=gt_format, gt_size=gt_size, **kwargs)


#: Where ``configs/synthetic.yaml`` keeps the synthetic set (generated there on first use).
DEFAULT_SYNTHETIC_ROOT = "data_cache/synthetic"


class SyntheticDataModule(FolderDataModule):
    """The synthetic set (folder format with GT extras); generated on first use.

    ``prepare_data`` calls ``dcpi.data.synthetic.generate(out=data_root, scenes, frames, height,
    width, seed, ...)`` if ``data_root`` does not exist (or is an empty folder, or holds an
    interrupted generation) and either ``generate`` is True or ``data_root`` is the default
    ``data_cache/synthetic``; it says so in one logged line. Any other missing ``data_root`` (a
    mistyped path) is a DatasetError that names it and says how to generate a set there.
    Arguments left as None take the generator's ``DEFAULT_*`` constants; ``height`` / ``width``
    left as None also mean "train at the stored resolution" (read from the first training image),
    so that no GT extra is resampled. Train/val samples carry ``depth_gt`` (sky = 150 m, as
    stored), ``flow_gt``, ``pose_gt`` and ``dynamic_mask``; test samples ``eval_mask`` (non-sky)
    and ``dynamic_mask`` (moving vehicles).
    """

    eval_protocol = "synthetic"

    def __init__(
        self,
        data_root: str = DEFAULT_SYNTHETIC_ROOT,
        height: Optional[int] = None,
        width: Optional[int] = None,
        scenes: Optional[int] = None,
        val_scenes: Optional[int] = None,
        test_scenes: Optional[int] = None,
        frames: Optional[int] = None,
        gen_seed: int = 0,
        generate: bool = False,
        load_gt_extras: bool = True,
        **kwargs,
    ):
        super().__init__(data_root, height=height, width=width, load_gt_extras=load_gt_extras, **kwargs)
        self.save_hyperparameters()
        self.scenes, self.val_scenes, self.test_scenes = scenes, val_scenes, test_scenes
        self.frames, self.gen_seed = frames, gen_seed
        self.generate = bool(generate)

    def _is_default_root(self) -> bool:
        root = Path(self.data_root)
        return os.path.normpath(str(root)) == os.path.normpath(DEFAULT_SYNTHETIC_ROOT) or (
            root.resolve() == Path(DEFAULT_SYNTHETIC_ROOT).resolve())

    def prepare_data(self) -> None:
        import inspect

        from dcpi.data import synthetic  # lazy: the generator is only needed once

        root = Path(self.data_root)
        marker = root / getattr(synthetic, "_INCOMPLETE", ".synthetic_incomplete")
        if root.exists() and (not root.is_dir() or any(root.iterdir())) and not marker.exists():
            return
        if not (self.generate or self._is_default_root() or marker.exists()):
            raise DatasetError(
                f"no synthetic set in {root}: to generate one there, set generate: true "
                f"(--data.init_args.generate true) or run `python -m dcpi.data.synthetic --out {root}`; "
                f"only the default folder {DEFAULT_SYNTHETIC_ROOT} is generated without asking",
                root,
            )

        accepted = inspect.signature(synthetic.generate).parameters
        kw: dict = {}
        for name in ("scenes", "val_scenes", "test_scenes", "frames", "height", "width"):
            val = getattr(self, name)
            if val is None:
                val = getattr(synthetic, f"DEFAULT_{name.upper()}", None)
            if val is not None and name in accepted:
                kw[name] = int(val)
        if "progress" in accepted:
            kw["progress"] = True  # first use on a fresh machine: show the generator's progress bar
        log.warning("generating the synthetic set in %s (%s)", root, ", ".join(f"{k}={v}" for k, v in kw.items()
                                                                               if k != "progress"))
        synthetic.generate(out=str(root), seed=int(self.gen_seed), **kw)

    def setup(self, stage: Optional[str] = None) -> None:
        self.prepare_data()  # no-op when the set exists
        super().setup(stage)

    def _size(self) -> tuple[int, int]:
        if self.height is not None and self.width is not None:
            return int(self.height), int(self.width)
        from .folder import _images_in, find_scene_list
        from .io import read_image
        from .splits import read_scene_list

        root = Path(self.data_root)
        scene = read_scene_list(find_scene_list(root, "train.txt"))[0]
        d = root / "training" / scene
        names = _images_in(d)
        if not names:
            raise DatasetError(f"no images in {d}")
        h, w = read_image(d / names[0]).shape[:2]
        self.height = int(self.height) if self.height is not None else h
        self.width = int(self.width) if self.width is not None else w
        return self.height, self.width


# ---------------------------------------------------------------------------------------------
# Make3D
# ---------------------------------------------------------------------------------------------
class Make3DDataModule(_DataModuleBase):
    """Make3D Test134 (zero-shot evaluation only: test / predict loaders)."""

    eval_protocol = "make3d"

    def __init__(
        self,
        data_root: str,
        split_file: Optional[str] = None,
        height: int = 192,
        width: int = 640,
        crop: bool = True,
        test_batch_size: int = 1,
        num_workers: int = 4,
        pin_memory: bool = True,
        check: bool = False,
    ):
        super().__init__(1, None, test_batch_size, num_workers, None, pin_memory, check)
        self.save_hyperparameters()
        self.data_root, self.split_file = data_root, split_file
        self.height, self.width, self.crop = height, width, crop

    def _make(self, split: str) -> Optional[Dataset]:
        if split != "test":
            return None
        return Make3DDataset(self.data_root, self.split_file, self.height, self.width, self.crop, MAKE3D_GT_SIZE)

    def train_dataloader(self):
        raise RuntimeError("Make3DDataModule is a test set (zero-shot evaluation); it has no training data")
