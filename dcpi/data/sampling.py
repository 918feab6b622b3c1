"""Resumable sampling for the training loader: its order, per-sample seeding and position.

:class:`EpochSampler` is the training order, a function of (seed, epoch) only;
:class:`KeyedAugment` runs each sample's augmentation under torch's CPU RNG seeded from (seed,
epoch, index); :class:`ResumableLoader` is the DataLoader that Lightning checkpoints, and it skips
the batches already consumed after a mid-epoch restart. Also here: the seed helpers and the
worker setup of every loader. The behaviour is described in :mod:`dcpi.data.datamodules`
("Determinism and resumption"). The loader state stored in checkpoints is a plain dict
(:meth:`ResumableLoader.state_dict`), so no checkpoint refers to these classes by name.
"""
from __future__ import annotations

import logging
import os
import random

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

log = logging.getLogger(__name__)

__all__ = ["worker_context", "worker_init_fn", "train_seed", "EpochSampler", "KeyedAugment", "ResumableLoader"]


def worker_context() -> str:
    """The multiprocessing start method of loader workers: forkserver where it exists, else spawn."""
    import multiprocessing as mp

    return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"


def worker_init_fn(worker_id: int) -> None:
    """One OpenCV thread per worker; numpy / random seeded from the worker's torch seed."""
    cv2.setNumThreads(1)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def train_seed(seed: int | None) -> int:
    """The training loader's seed: ``seed`` if given, else ``seed_everything``'s (``PL_GLOBAL_SEED``), else 0."""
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

    def __init__(self, dataset: Dataset, seed: int, num_replicas: int | None = None,
                 rank: int | None = None) -> None:
        import torch.distributed as dist

        on = dist.is_available() and dist.is_initialized()
        if num_replicas is None:
            num_replicas = dist.get_world_size() if on else 1
        if rank is None:
            rank = dist.get_rank() if on else 0
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=int(seed))
        self._resume: tuple[int, int] | None = None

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

    def __init__(self, dataset: KeyedAugment, *args, sampler: Sampler | None = None, **kwargs) -> None:
        if not isinstance(dataset, KeyedAugment):
            raise TypeError(f"ResumableLoader needs a KeyedAugment dataset, got {type(dataset).__name__}")
        super().__init__(dataset, *args, sampler=sampler, **kwargs)
        self._epoch: int | None = None  # the epoch whose batches _handed_out counts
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
