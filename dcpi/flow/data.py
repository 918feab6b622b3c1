"""GT-flow DataModules: the synthetic flow set, KITTI Flow 2015, MPI-Sintel, FlyingChairs.

A batch holds ``img_t``, ``img_s`` (B,3,H,W) float in [0,1], ``flow_gt`` (B,2,H,W) ``F_{t->s}``
in pixels, ``valid`` and ``dynamic`` (B,1,H,W) bool and ``name`` (the pair's id). Training pairs
are cropped to ``crop`` (if set) and augmented (:class:`dcpi.flow.FlowAugmentation`); validation and
test pairs are read as stored. The files and their conventions: :mod:`dcpi.flow.sources`.

``SyntheticFlowDataModule`` generates its set on first use (``purpose`` "flow" in its
``meta.json``) with its own seed, at the size, texture contrast and image format of the depth set
it serves (``depth_root``), and refuses a set that shares a seed or a scene with that depth set.
Its test split is, by default, the depth set's validation scenes (the kind of frames the prior
will see), so the flow net is tested on scenes it was never trained or validated on.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from dcpi.data.io import DatasetError, read_image, read_mask

from .augment import FlowAugmentation, augment
from .formats import read_flow
from .sources import (
    FlowPair,
    chairs_pairs,
    check_disjoint,
    check_flow_purpose,
    kitti_pairs,
    read_meta,
    sintel_pairs,
    sintel_scenes,
    synthetic_pairs,
)

__all__ = ["FlowPairDataset", "FlowDataModule", "SyntheticFlowDataModule", "KittiFlowDataModule",
           "SintelFlowDataModule", "ChairsFlowDataModule", "DEFAULT_FLOW_ROOT", "read_pair"]

log = logging.getLogger("dcpi.flow")
DEFAULT_FLOW_ROOT = "data_cache/synthetic_flow"
#: Sintel has no official validation split; these five training scenes are ours
SINTEL_VAL_SCENES = ["ambush_2", "bamboo_2", "cave_4", "market_6", "temple_2"]


def read_pair(pair: FlowPair) -> dict[str, Any]:
    """One pair as tensors (the module docstring's keys, unbatched)."""
    img_t, img_s = read_image(pair.img_t), read_image(pair.img_s)
    flow, valid = read_flow(pair.flow)
    hw = img_t.shape[:2]
    if img_s.shape[:2] != hw or flow.shape[1:] != hw:
        raise DatasetError(f"pair {pair.name}: sizes differ: {pair.img_t} {hw}, {pair.img_s} {img_s.shape[:2]}, "
                           f"{pair.flow} {flow.shape[1:]}", pair.flow)
    masks = {}
    for key, path in (("dynamic", pair.dynamic), ("invalid", pair.invalid)):
        m = np.zeros(hw, bool) if path is None else read_mask(path)
        if m.shape != hw:
            raise DatasetError(f"mask {path} is {m.shape}, its pair {pair.name} is {hw}", path)
        masks[key] = m
    valid = valid & ~masks["invalid"]

    def img(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float() / 255.0

    return {"img_t": img(img_t), "img_s": img(img_s), "flow_gt": torch.from_numpy(flow),
            "valid": torch.from_numpy(valid)[None], "dynamic": torch.from_numpy(masks["dynamic"])[None],
            "name": pair.name}


class FlowPairDataset(Dataset):
    """Pairs read by :func:`read_pair`, cropped and augmented when ``augmentation`` / ``crop`` are set."""

    def __init__(self, pairs: Sequence[FlowPair], augmentation: FlowAugmentation | None = None,
                 crop: Sequence[int] | None = None) -> None:
        self.pairs, self.augmentation, self.crop = list(pairs), augmentation, crop

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> dict[str, Any]:
        sample = read_pair(self.pairs[i])
        if self.crop is not None or self.augmentation is not None:
            sample = augment(sample, self.augmentation, self.crop)
        return sample


class FlowDataModule(L.LightningDataModule):
    """The base of the GT-flow DataModules: loaders, crop, augmentation; subclasses list the pairs
    (``_pairs(split)`` for "train", "val", "test").

    Args:
        batch_size: training batch size.
        val_batch_size: validation / test batch size (1 for sets of mixed image sizes).
        num_workers: DataLoader workers.
        crop: training crop [height, width] (None: the whole image; every image must then be the same size).
        augmentation: the training augmentation (:class:`dcpi.flow.FlowAugmentation`).
        pin_memory: DataLoader's.
    """

    def __init__(self, batch_size: int = 4, val_batch_size: int = 1, num_workers: int = 2,
                 crop: list[int] | None = None,
                 augmentation: FlowAugmentation = FlowAugmentation(),  # noqa: B008 - copied below
                 pin_memory: bool = False) -> None:
        super().__init__()
        if isinstance(augmentation, dict):
            augmentation = FlowAugmentation(**augmentation)
        if batch_size < 1 or val_batch_size < 1 or num_workers < 0:
            raise ValueError(f"{type(self).__name__}: batch sizes must be >= 1 and num_workers >= 0, got "
                             f"{batch_size}, {val_batch_size}, {num_workers}")
        if crop is not None and (len(crop) != 2 or min(crop) < 1):
            raise ValueError(f"{type(self).__name__}: crop must be [height, width], got {crop}")
        self.batch_size, self.val_batch_size, self.num_workers = int(batch_size), int(val_batch_size), int(num_workers)
        self.crop = None if crop is None else [int(c) for c in crop]
        self.augmentation = FlowAugmentation(**asdict(augmentation))
        self.pin_memory = pin_memory
        self.datasets: dict[str, FlowPairDataset] = {}

    def _save(self) -> None:
        """``save_hyperparameters`` of the subclass's arguments, the augmentation as a plain dict
        (a checkpoint loads with ``weights_only=True``)."""
        self.save_hyperparameters(ignore=["augmentation"])
        self.hparams["augmentation"] = asdict(self.augmentation)

    def _pairs(self, split: str) -> list[FlowPair]:  # pragma: no cover - abstract
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        splits = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), None: ("train", "val", "test")}
        for split in splits.get(stage, ("train", "val", "test")):
            if split in self.datasets:
                continue
            pairs = self._pairs(split)
            if not pairs:
                raise DatasetError(f"{type(self).__name__}: the {split} split has no pairs")
            train = split == "train"
            self.datasets[split] = FlowPairDataset(pairs, self.augmentation if train else None,
                                                   self.crop if train else None)

    def _loader(self, split: str) -> DataLoader:
        if split not in self.datasets:
            self.setup({"train": "fit", "val": "validate", "test": "test"}[split])
        train = split == "train"
        return DataLoader(self.datasets[split], batch_size=self.batch_size if train else self.val_batch_size,
                          shuffle=train, drop_last=train and len(self.datasets[split]) >= self.batch_size,
                          num_workers=self.num_workers, pin_memory=self.pin_memory,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train")

    def val_dataloader(self) -> DataLoader:
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._loader("test")


class SyntheticFlowDataModule(FlowDataModule):
    """A synthetic set generated for flow training (see the module docstring).

    Args:
        data_root: the flow set; generated there on first use if it is the default folder or
            ``generate`` is true (any other missing folder is an error).
        depth_root: the depth set the prior serves: the flow set may share no seed or scene with it,
            takes its image size, texture contrast and format, and is tested on its scenes. None:
            no check, the generator's defaults, the test split is the flow set's validation scenes.
        gen_seed, scenes, val_scenes, frames: the flow set's generation (its training and validation
            scenes; it has no test scenes).
        generate: generate a missing ``data_root`` other than the default one.
        include_sky: supervise sky pixels too (their GT flow is that of a surface at 150 m).
        test_split: "depth_val" / "depth_train" (the depth set's scenes) or "val" (the flow set's).
        **kwargs: :class:`FlowDataModule`'s (batch sizes, workers, crop, augmentation).
    """

    def __init__(self, data_root: str = DEFAULT_FLOW_ROOT, depth_root: str | None = "data_cache/synthetic",
                 gen_seed: int = 100, scenes: int = 24, val_scenes: int = 2, frames: int = 20,
                 generate: bool = False, include_sky: bool = False, test_split: str = "depth_val", **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if test_split not in ("depth_val", "depth_train", "val"):
            raise ValueError(f"test_split must be 'depth_val', 'depth_train' or 'val', got {test_split!r}")
        if test_split != "val" and depth_root is None:
            raise ValueError(f"test_split {test_split!r} needs a depth_root (or test_split: val)")
        self.data_root, self.depth_root = str(data_root), None if depth_root is None else str(depth_root)
        self.gen_seed, self.scenes, self.val_scenes, self.frames = int(gen_seed), int(scenes), int(val_scenes), int(frames)
        self.generate, self.include_sky, self.test_split = bool(generate), bool(include_sky), test_split
        self._save()

    def _generation(self) -> dict[str, Any]:
        kw: dict[str, Any] = dict(scenes=self.scenes, val_scenes=self.val_scenes, test_scenes=0, frames=self.frames,
                                  seed=self.gen_seed, purpose="flow")
        if self.depth_root is not None:
            try:
                dmeta, dpath = read_meta(Path(self.depth_root))
            except DatasetError as e:
                raise DatasetError(f"{e}. The flow set is made for the depth set at depth_root (its size, contrast "
                                   "and format; no shared scene): generate that one first (python cli.py fit --config "
                                   "configs/synthetic.yaml does, into data_cache/synthetic), or set depth_root: null",
                                   e.path) from None
            kw.update(height=int(dmeta["height"]), width=int(dmeta["width"]), ext=dmeta.get("ext", "jpg"),
                      texture_contrast=float(dmeta.get("texture_contrast", 1.0)))
        return kw

    def prepare_data(self) -> None:
        from dcpi.data.synthetic import write

        root = Path(self.data_root)
        kw = self._generation()
        if (root / "meta.json").is_file():
            meta, path = read_meta(root)
            check_flow_purpose(meta, path, None if self.depth_root is None else Path(self.depth_root) / "meta.json")
            bad = write.meta_mismatches(meta, **kw)
            if bad:
                raise DatasetError(f"{path}: the flow set there was generated with "
                                   + ", ".join(f"{k}={h}" for k, (h, _) in bad.items()) + ", but this config asks for "
                                   + ", ".join(f"{k}={w}" for k, (_, w) in bad.items())
                                   + f"; point data_root elsewhere or remove {root} to regenerate it", path)
            return
        if self.depth_root is not None:
            dmeta, dpath = read_meta(Path(self.depth_root))
            if dmeta.get("seed") == self.gen_seed:
                raise DatasetError(f"gen_seed {self.gen_seed} is the seed of the depth set {dpath}: the flow set "
                                   f"{root} would repeat its scenes; choose another gen_seed", dpath)
        default = os.path.normpath(str(root)) == os.path.normpath(DEFAULT_FLOW_ROOT)
        if root.exists() and any(root.iterdir()) and not (root / write.INCOMPLETE_MARKER).exists():
            raise DatasetError(f"{root} holds files but no synthetic set (no meta.json); point data_root elsewhere", root)
        if not (self.generate or default):
            raise DatasetError(f"no synthetic flow set in {root}: set generate: true to generate one there", root)
        log.warning("generating the synthetic flow set in %s (%s)", root, ", ".join(f"{k}={v}" for k, v in kw.items()))
        write.generate(root, progress=True, **kw)

    def setup(self, stage: str | None = None) -> None:
        self.prepare_data()  # no-op when the set exists
        if self.depth_root is not None:
            check_disjoint(Path(self.data_root), Path(self.depth_root))
        super().setup(stage)

    def _pairs(self, split: str) -> list[FlowPair]:
        root, scenes_of = Path(self.data_root), "train" if split == "train" else "val"
        if split == "test" and self.test_split != "val":
            root, scenes_of = Path(self.depth_root), self.test_split[len("depth_"):]
        meta, _ = read_meta(root)
        return synthetic_pairs(root, meta.get(scenes_of) or [], self.include_sky)


class KittiFlowDataModule(FlowDataModule):
    """KITTI Flow 2015's 200 training pairs (``data_root/training``); test = validation.

    Args:
        data_root: the folder holding ``training/image_2``, ``training/flow_occ`` ...
        flow: "occ" (all pixels, ``flow_occ``) or "noc" (non-occluded, ``flow_noc``).
        val_ids: the validation pairs (None: every fifth, 0, 5, ..., 195); the rest train.
        crop: the training crop (RAFT's KITTI crop: 288 x 960).
        **kwargs: :class:`FlowDataModule`'s.
    """

    def __init__(self, data_root: str, flow: str = "occ", val_ids: list[int] | None = None,
                 crop: list[int] | None = [288, 960], **kwargs: Any) -> None:  # noqa: B006 - shown by the CLI
        super().__init__(crop=crop, **kwargs)
        if flow not in ("occ", "noc"):
            raise ValueError(f"flow must be 'occ' or 'noc', got {flow!r}")
        self.data_root, self.flow, self.val_ids = str(data_root), flow, val_ids
        self._save()

    def _pairs(self, split: str) -> list[FlowPair]:
        every = [p.name for p in kitti_pairs(Path(self.data_root), None, self.flow)]
        ids = [int(n) for n in every]
        val = set(self.val_ids) if self.val_ids is not None else {i for i in ids if i % 5 == 0}
        chosen = [i for i in ids if (i in val) == (split != "train")]
        return kitti_pairs(Path(self.data_root), chosen, self.flow)


class SintelFlowDataModule(FlowDataModule):
    """MPI-Sintel's training set (``data_root/training``); test = validation.

    Args:
        data_root: the folder holding ``training/clean``, ``training/final``, ``training/flow``.
        pass_name: "clean" or "final".
        val_scenes: the validation scenes (default: five of the 23, our choice; Sintel has no
            official split); the rest train.
        crop: the training crop (RAFT's Sintel crop: 368 x 768).
        **kwargs: :class:`FlowDataModule`'s.
    """

    def __init__(self, data_root: str, pass_name: str = "clean", val_scenes: list[str] = SINTEL_VAL_SCENES,
                 crop: list[int] | None = [368, 768], **kwargs: Any) -> None:  # noqa: B006
        super().__init__(crop=crop, **kwargs)
        if pass_name not in ("clean", "final"):
            raise ValueError(f"pass_name must be 'clean' or 'final', got {pass_name!r}")
        self.data_root, self.pass_name, self.val_scenes = str(data_root), pass_name, list(val_scenes)
        self._save()

    def _pairs(self, split: str) -> list[FlowPair]:
        every = sintel_scenes(Path(self.data_root), self.pass_name)
        unknown = sorted(set(self.val_scenes) - set(every))
        if unknown:
            raise DatasetError(f"val_scenes {unknown} are not in {Path(self.data_root) / 'training' / self.pass_name}",
                               Path(self.data_root))
        scenes = [s for s in every if (s in self.val_scenes) == (split != "train")]
        return sintel_pairs(Path(self.data_root), scenes, self.pass_name)


class ChairsFlowDataModule(FlowDataModule):
    """FlyingChairs (``data_root/data/*_img1.ppm`` ...) split by its ``FlyingChairs_train_val.txt``;
    test = validation.

    Args:
        data_root: the FlyingChairs_release folder.
        split_file: the split file (None: ``data_root/FlyingChairs_train_val.txt``).
        crop: the training crop (RAFT's: 368 x 496).
        **kwargs: :class:`FlowDataModule`'s.
    """

    def __init__(self, data_root: str, split_file: str | None = None,
                 crop: list[int] | None = [368, 496], **kwargs: Any) -> None:  # noqa: B006
        super().__init__(crop=crop, **kwargs)
        self.data_root, self.split_file = str(data_root), split_file
        self._save()

    def _pairs(self, split: str) -> list[FlowPair]:
        return chairs_pairs(Path(self.data_root), "train" if split == "train" else "val",
                            None if self.split_file is None else Path(self.split_file))
