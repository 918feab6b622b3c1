"""What every dataset shares: frame ids and stride, the batch-contract sample, augmentation.

A dataset subclass builds an index at construction time (so that missing files are found at
once) and implements ``_load_train(i)`` / ``_load_test(i)``; :class:`SequenceDataset` turns the
loaded uint8 frames and source-resolution K into the sample of ``docs/batch.md``.

Images are produced at scale 0 only; ``K_scales`` carries K for every scale (the LightningModule
upsamples its multi-scale disparities to full resolution, Monodepth2-style, so it never needs
the downscaled images).

Intrinsics that do not fit their images. K is in pixels of the stored images, so a scene stored
at another size than its ``cam.txt`` was written for (resized, K not rescaled) trains with the
wrong geometry and nothing fails. :func:`intrinsics_problem` is the rule the datasets check each
loaded sample's K against (``W x H`` the stored image size, ``cx, cy, fx, fy`` from K):

1. the principal point must lie in the image: ``0 <= cx <= W`` and ``0 <= cy <= H``;
2. it must not sit where an image of another size would have it on both axes:
   ``sx = cx / (W/2)`` and ``sy = cy / (H/2)`` (1 = the centre) must not be both above 1.4 or
   both below 1/1.4. A K written for an image s times the size has ``sx ~ sy ~ s``; a crop on
   one side moves the principal point along one axis only and passes;
3. the focal lengths must be plausible for the size: ``0.1 <= fx/W <= 10`` and
   ``0.1 <= fy/H <= 10`` (a field of view between about 6 and 157 degrees; a K normalised by the
   image size, ``fx ~ 0.6``, fails here).

The intrinsics of KITTI (all dates), DDAD, nuScenes, Waymo, Cityscapes and NYU pass at their
native size and at any size they are resized to with K scaled along; the same K on an image 2x
or 0.5x the size fails rule 2 (``tests/test_data_base.py``). A sample whose K fails is used
as it is (K scaled to the network size as always), with a :class:`~dcpi.data.io.DataWarning`
that names the K's file, the image and its size, once per (K file, image size) and process; the
data check reports it for every such scene.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import Dataset

from dcpi.geometry import flip_intrinsics

from .io import DatasetError, ThreadCollector, data_warning, listing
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
           "lenient_index", "index_problems", "intrinsics_problem"]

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


def lenient_index() -> AbstractContextManager[list]:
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


#: rule 2 of the module docstring: the principal point's offset factor on both axes
PP_SCALE_LIMIT = 1.4
#: rule 3: the plausible range of fx/W and fy/H
FOCAL_RANGE = (0.1, 10.0)


def intrinsics_problem(K: np.ndarray, hw: Sequence[int]) -> str | None:
    """Why the (3,3) ``K`` (pixels) cannot be the intrinsics of an image of size ``hw`` = (H, W),
    or None. The rule is the module docstring's; it is a heuristic, so callers warn."""
    H, W = int(hw[0]), int(hw[1])
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    sx, sy = cx / (W / 2), cy / (H / 2)
    pp = f"principal point (cx, cy) = ({cx:.6g}, {cy:.6g})"
    lo, hi = FOCAL_RANGE
    focal_ok = lo <= fx / W <= hi and lo <= fy / H <= hi
    if not focal_ok and max(abs(fx), abs(fy), abs(cx), abs(cy)) <= 4:
        return (f"K = {np.round(np.asarray(K, np.float64), 6).tolist()} looks normalised by the image size; "
                "it must be in pixels of the stored image (fx ~ 0.6 W, cx ~ W/2)")
    if sx > 0 and sy > 0 and (min(sx, sy) > PP_SCALE_LIMIT or max(sx, sy) < 1 / PP_SCALE_LIMIT):
        s = (sx * sy) ** 0.5
        outside = "lies outside the image and " if not (cx <= W and cy <= H) else ""
        return (f"{pp} {outside}sits where an image about {s:.2g}x this size ({round(H * s)}x{round(W * s)}) has "
                f"its centre, at ({sx / 2:.2f} W, {sy / 2:.2f} H) of this one (was the image resized without "
                "rescaling K?)")
    if not (0 <= cx <= W and 0 <= cy <= H):
        return f"{pp} lies outside the image"
    if not focal_ok:
        return (f"focal lengths (fx, fy) = ({fx:.6g}, {fy:.6g}) are {fx / W:.3g} W and {fy / H:.3g} H, outside "
                f"[{lo:g}, {hi:g}] (a field of view between about 6 and 157 degrees)")
    return None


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
    pseudo_depth: np.ndarray | None = None  # (h',w') float32
    depth_gt: np.ndarray | None = None  # (h',w') float32
    flow_gt: np.ndarray | None = None  # (2,h',w') float32, pixels of its own size
    pose_gt: np.ndarray | None = None  # (4,4)
    poses_gt: np.ndarray | None = None  # (F,4,4): T target -> each frame, frame_ids order
    dynamic_mask: np.ndarray | None = None  # (h',w') bool
    K_path: str | None = None  # the file K was read from (cam.txt), for messages


@dataclass
class TestItem:
    image: np.ndarray  # uint8 (h,w,3) RGB
    K: np.ndarray  # (3,3) in pixels of image
    depth_gt: np.ndarray  # (Hg,Wg) float32
    eval_mask: np.ndarray | None = None  # (Hg,Wg) bool
    dynamic_mask: np.ndarray | None = None  # (Hg,Wg) bool
    path: str = ""
    K_path: str | None = None  # the file K was read from (cam file), for messages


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
        augment: bool | None = None,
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
        for img, p in zip(item.images[1:], item.paths[1:] or [""] * (len(item.images) - 1), strict=True):
            if img.shape[:2] != src_hw:
                raise DatasetError(
                    f"frame {p} has size {img.shape[0]}x{img.shape[1]}, the target frame "
                    f"{item.paths[0] if item.paths else ''} {src_hw[0]}x{src_hw[1]}", p or None,
                )

    def check_intrinsics(self, item: TrainItem | TestItem, once: bool = True) -> str | None:
        """A :class:`~dcpi.data.io.DataWarning` (returned too) when the item's K does not fit its
        image (:func:`intrinsics_problem`): it names the K's file, the image and its size, and says
        that K is used as it is. ``once``: at most once per (K file, image size) in this process
        (the loaders); the data check passes False."""
        image, path = (item.images[0], item.paths[0] if item.paths else "") if isinstance(item, TrainItem) else (
            item.image, item.path)
        hw = tuple(image.shape[:2])
        why = intrinsics_problem(item.K, hw)
        if why is None:
            return None
        folder = os.path.dirname(path) if path else "this dataset"
        key = (item.K_path or folder, hw)
        if once:
            warned = self.__dict__.setdefault("_K_warned", set())
            if key in warned:
                return None
            warned.add(key)
        # one message per (K file, folder, size): the data check reports it once per scene
        head = f"intrinsics {item.K_path}" if item.K_path else "the intrinsics (K)"
        msg = (f"{head} do not fit the {hw[0]}x{hw[1]} (HxW) images in {folder}: {why}; K is used as it is "
               "(scaled to the network input size like any K), so this scene's geometry is wrong if the file "
               "was written for another image size")
        data_warning(msg, item.K_path or folder)
        return msg

    def _build_train(self, item: TrainItem, index: int) -> dict:
        H, W = self.height, self.width
        src_hw = item.images[0].shape[:2]
        self.check_frame_sizes(item)
        self.check_intrinsics(item)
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
        self.check_intrinsics(item)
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
