"""What every dataset shares: frame ids and stride, the batch-contract sample, augmentation.

A dataset subclass builds an index at construction time (so that missing files are found at
once) and implements ``_load_train(i)`` / ``_load_test(i)``; :class:`SequenceDataset` turns the
loaded uint8 frames and source-resolution K into the sample of ``docs/batch.md``.

Images are produced at scale 0 only; ``K_scales`` carries K for every scale (the LightningModule
upsamples its multi-scale disparities to full resolution, Monodepth2-style, so it never needs
the downscaled images).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import ContextManager, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from dcpi.geometry import flip_intrinsics

from .io import DatasetError, ThreadCollector, listing
from .transforms import (
    K_pyramid,
    apply_jitter,
    flip_pose,
    images_to_tensor,
    resize_flow,
    resize_image,
    resize_nearest,
    sample_aug,
    scale_K,
)

log = logging.getLogger(__name__)

__all__ = ["SequenceDataset", "TrainItem", "TestItem", "check_frame_ids", "check_missing", "SPLITS",
           "lenient_index", "index_problems"]

SPLITS = ("train", "val", "test")


def check_frame_ids(frame_ids: Sequence[int], stride: int) -> list[int]:
    ids = [int(i) for i in frame_ids]
    if not ids or ids[0] != 0:
        raise ValueError(f"frame_ids must start with 0 (the target frame), got {list(frame_ids)}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"frame_ids must be distinct, got {ids}")
    if int(stride) < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    return ids


_lenient = ThreadCollector()


def lenient_index() -> ContextManager[list]:
    """``with lenient_index() as problems:`` -- datasets built in this thread record the problems
    of their index (as ``(path, message)``) and leave out the samples concerned instead of
    raising at the first one. The data check (:mod:`dcpi.data.check`) builds datasets this way."""
    return _lenient.collect()


def index_problems(problems: Sequence[tuple[str, str]]) -> bool:
    """Inside :func:`lenient_index`: record ``problems`` and return True (the caller goes on
    without the samples concerned). Otherwise False (the caller raises)."""
    sink = _lenient.active()
    if sink is None:
        return False
    sink.extend(problems)
    return True


def _missing_entry(entry: str, source) -> tuple[str, str]:
    path = entry.split(" (", 1)[0]
    return path, f"missing file {entry} for {source}"


def check_missing(source, missing: list, missing_nb: list, allow_missing_neighbors: bool) -> None:
    """Index-build verdict: missing target frames (or GT) always raise; missing neighbours raise
    unless ``allow_missing_neighbors`` (then a warning; the caller uses the centre frame). Inside
    :func:`lenient_index` they are recorded instead (the caller drops the samples concerned)."""
    record = list(missing) + ([] if allow_missing_neighbors else list(missing_nb))
    if record and index_problems([_missing_entry(m, source) for m in record]):
        return
    if missing:
        raise DatasetError(listing(f"{len(missing)} missing file(s) for {source}", missing))
    if missing_nb:
        if not allow_missing_neighbors:
            raise DatasetError(
                listing(
                    f"{len(missing_nb)} missing neighbour frame(s) for {source} (pass "
                    "allow_missing_neighbors=True to use the centre frame instead, as the official code does)",
                    missing_nb,
                )
            )
        log.warning(
            "%d missing neighbour frame(s) for %s replaced by the centre frame, e.g. %s",
            len(missing_nb), source, missing_nb[0],
        )


def read_pseudo_depth(path) -> np.ndarray:
    """A pseudo-depth PNG (the release's ``leres_depth/<stem>.png``, 16-bit, one channel used) as
    float32 (h,w); a missing or unreadable file is a DatasetError naming it."""
    from .io import read_png_unchanged

    arr = read_png_unchanged(path, "pseudo-depth")
    if arr.ndim == 3:
        arr = arr[..., 0]
    return arr.astype(np.float32)


@dataclass
class TrainItem:
    """What a subclass loads for a train/val sample (source resolution)."""

    images: list  # uint8 (h,w,3) RGB, in frame_ids order
    K: np.ndarray  # (3,3) in pixels of images[0]
    paths: list = field(default_factory=list)  # for error messages
    pseudo_depth: Optional[np.ndarray] = None  # (h',w') float32
    depth_gt: Optional[np.ndarray] = None  # (h',w') float32
    flow_gt: Optional[np.ndarray] = None  # (2,h',w') float32, pixels of its own size
    pose_gt: Optional[np.ndarray] = None  # (4,4)
    poses_gt: Optional[np.ndarray] = None  # (F,4,4): T target -> each frame, frame_ids order
    dynamic_mask: Optional[np.ndarray] = None  # (h',w') bool


@dataclass
class TestItem:
    image: np.ndarray  # uint8 (h,w,3) RGB
    K: np.ndarray  # (3,3) in pixels of image
    depth_gt: np.ndarray  # (Hg,Wg) float32
    eval_mask: Optional[np.ndarray] = None  # (Hg,Wg) bool
    dynamic_mask: Optional[np.ndarray] = None  # (Hg,Wg) bool
    path: str = ""


class SequenceDataset(Dataset):
    """Base class: builds batch-contract samples (see ``docs/batch.md``).

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``.
        height, width: network input size (scale 0).
        frame_ids: offsets of the frames of a snippet, target first (default ``[0, -1, 1]``).
        stride: frame offsets are multiplied by it (``frame_ids`` in the sample are the products).
        num_scales: number of scales in ``K_scales``.
        augment: flip + colour jitter; default True for ``"train"`` only.
        flip_p, jitter_p: probabilities of a horizontal flip / of colour jitter per sample.
    """

    def __init__(
        self,
        split: str,
        height: int,
        width: int,
        frame_ids: Sequence[int] = (0, -1, 1),
        stride: int = 1,
        num_scales: int = 4,
        augment: Optional[bool] = None,
        flip_p: float = 0.5,
        jitter_p: float = 0.5,
    ):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if height < 1 or width < 1:
            raise ValueError(f"height and width must be positive, got {height}x{width}")
        if num_scales < 1:
            raise ValueError(f"num_scales must be >= 1, got {num_scales}")
        self.split = split
        self.height, self.width = int(height), int(width)
        self.frame_ids = check_frame_ids(frame_ids, stride) if split != "test" else [0]
        self.stride = int(stride)
        self.offsets = [i * self.stride for i in self.frame_ids]
        self.num_scales = int(num_scales)
        self.augment = (split == "train") if augment is None else bool(augment)
        self.flip_p = float(flip_p)
        self.jitter_p = float(jitter_p)

    # -- subclass interface -------------------------------------------------------------------
    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _load_train(self, index: int) -> TrainItem:  # pragma: no cover - abstract
        raise NotImplementedError

    def _load_test(self, index: int) -> TestItem:  # pragma: no cover - abstract
        raise NotImplementedError

    def sample_paths(self, index: int) -> list[str]:
        """The main files of sample ``index`` (frames; test: image and GT), for messages."""
        return []

    def describe(self, index: int) -> str:
        paths = self.sample_paths(index)
        return f"sample {index} ({paths[0]})" if paths else f"sample {index}"

    # -- sample building ---------------------------------------------------------------------
    def __getitem__(self, index: int) -> dict:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(index)
        if self.split == "test":
            return self._build_test(self._load_test(index), index)
        return self._build_train(self._load_train(index), index)

    @staticmethod
    def check_frame_sizes(item: TrainItem) -> None:
        """Every frame of a snippet must have the target frame's size."""
        src_hw = item.images[0].shape[:2]
        for img, p in zip(item.images[1:], item.paths[1:] or [""] * len(item.images)):
            if img.shape[:2] != src_hw:
                raise DatasetError(
                    f"frame {p} has size {img.shape[0]}x{img.shape[1]}, the target frame "
                    f"{item.paths[0] if item.paths else ''} {src_hw[0]}x{src_hw[1]}", p or None,
                )

    def _build_train(self, item: TrainItem, index: int) -> dict:
        H, W = self.height, self.width
        src_hw = item.images[0].shape[:2]
        self.check_frame_sizes(item)
        frames = images_to_tensor([resize_image(im, H, W) for im in item.images])
        K = scale_K(item.K, src_hw, (H, W))
        aug = sample_aug(self.flip_p, self.jitter_p) if self.augment else None
        flip = bool(aug is not None and aug.flip)

        extras: dict = {}
        if item.pseudo_depth is not None:
            extras["pseudo_depth"] = torch.from_numpy(
                np.ascontiguousarray(resize_nearest(item.pseudo_depth.astype(np.float32), H, W))
            )[None]
        if item.depth_gt is not None:
            extras["depth_gt"] = torch.from_numpy(np.ascontiguousarray(resize_nearest(item.depth_gt, H, W)))[None]
        if item.dynamic_mask is not None:
            extras["dynamic_mask"] = torch.from_numpy(np.ascontiguousarray(resize_nearest(item.dynamic_mask, H, W)))[None]
        if item.flow_gt is not None:
            extras["flow_gt"] = torch.from_numpy(np.ascontiguousarray(resize_flow(item.flow_gt.astype(np.float32), H, W)))
        for k in ("pose_gt", "poses_gt"):
            if getattr(item, k) is not None:
                extras[k] = torch.as_tensor(getattr(item, k), dtype=torch.float32)

        if flip:
            frames = frames.flip(-1)
            K = flip_intrinsics(K, W)
            for k in ("pseudo_depth", "depth_gt", "dynamic_mask"):
                if k in extras:
                    extras[k] = extras[k].flip(-1)
            if "flow_gt" in extras:
                f = extras["flow_gt"].flip(-1)
                f[0] = -f[0]
                extras["flow_gt"] = f
            for k in ("pose_gt", "poses_gt"):
                if k in extras:
                    extras[k] = flip_pose(extras[k])

        frames_aug = apply_jitter(frames, aug.jitter) if (aug is not None and aug.jitter is not None) else frames
        sample = {
            "frames": frames,
            "frames_aug": frames_aug,
            "frame_ids": torch.tensor(self.offsets, dtype=torch.int64),
            "K": K,
            "K_scales": K_pyramid(K, H, W, self.num_scales),
            "flipped": torch.tensor(flip),
            "index": torch.tensor(index, dtype=torch.int64),
        }
        sample.update(extras)
        return sample

    def _build_test(self, item: TestItem, index: int) -> dict:
        H, W = self.height, self.width
        src_hw = item.image.shape[:2]
        image = images_to_tensor([resize_image(item.image, H, W)])[0]
        sample = {
            "image": image,
            "depth_gt": torch.from_numpy(np.ascontiguousarray(item.depth_gt, dtype=np.float32))[None],
            "K": scale_K(item.K, src_hw, (H, W)),
            "index": torch.tensor(index, dtype=torch.int64),
        }
        g_hw = item.depth_gt.shape
        for key in ("eval_mask", "dynamic_mask"):
            m = getattr(item, key)
            if m is not None:
                if m.shape != g_hw:
                    m = resize_nearest(m, *g_hw)
                sample[key] = torch.from_numpy(np.ascontiguousarray(m, dtype=bool))[None]
        return sample
