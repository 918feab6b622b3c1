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
``torch.initial_seed()``. The sampler, the per-sample seeding and the stateful loader are in
:mod:`dcpi.data.sampling`; the loader plumbing all DataModules share is in :mod:`dcpi.data.loaders`.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Literal

from torch.utils.data import Dataset

from .folder import FolderDataset, FolderTestDataset
from .io import DatasetError, check_dir
from .kitti import KittiRawDataset, KittiTestDataset
from .loaders import DataModuleBase
from .make3d import MAKE3D_GT_SIZE, Make3DDataset

log = logging.getLogger(__name__)

__all__ = [
    "KittiDataModule",
    "FolderDataModule",
    "SyntheticDataModule",
    "Make3DDataModule",
]


# ---------------------------------------------------------------------------------------------
# KITTI raw
# ---------------------------------------------------------------------------------------------
class KittiDataModule(DataModuleBase):
    """KITTI raw (Monodepth2 layout).

    Args:
        data_root: KITTI raw root.
        split_dir: folder with ``train_files.txt`` / ``val_files.txt`` (e.g. ``splits/eigen_zhou``).
        test_split_dir: folder with ``test_files.txt`` (e.g. ``splits/eigen`` or
            ``splits/eigen_benchmark``); default ``split_dir`` if it has one.
        test_gt: ``"auto"`` | ``"velodyne"`` | ``"benchmark"`` | ``"npz"`` (see
            :class:`~dcpi.data.kitti.KittiRawDataset`).
        gt_depths_path: exported ``gt_depths.npz`` (``python -m dcpi.data.kitti export-gt``).
        pseudo_depth: pseudo-depth folder inside each image folder (the release's ``leres_depth``:
            ``<date>/<drive>_sync/image_0X/data/leres_depth/<frame>.png``) for the normal loss.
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
        val_batch_size: int | None = None,
        test_batch_size: int = 1,
        num_workers: int = 4,
        test_split_dir: str | None = None,
        test_gt: str = "auto",
        gt_depths_path: str | None = None,
        img_ext: str = "auto",
        flip_p: float = 0.5,
        jitter_p: float = 0.5,
        allow_missing_neighbors: bool = False,
        seed: int | None = None,
        pin_memory: bool = True,
        check: bool = False,
        pseudo_depth: str | None = None,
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
            pseudo_depth=pseudo_depth,
        )
        self.test_gt = test_gt
        bench = test_gt == "benchmark" or "eigen_benchmark" in str(test_split_dir or split_dir)
        self.eval_protocol = "kitti_eigen_benchmark" if bench else "kitti_eigen"
        self.gt_depths_path = gt_depths_path

    def make_dataset(self, split: str) -> Dataset | None:
        check_dir(self.data_root, "KITTI raw root (data_root)")
        if split == "train":
            return KittiRawDataset(self.data_root, str(self.split_dir / "train_files.txt"), "train", **self.ds_kwargs)
        if split == "val":
            f = self.split_dir / "val_files.txt"
            if not f.is_file():
                self.val_off_reason = f"no {f}"
                return None
            return KittiRawDataset(self.data_root, str(f), "val", **self.ds_kwargs)
        d = self.test_split_dir or self.split_dir
        return KittiTestDataset(
            self.data_root, str(d / "test_files.txt"), gt=self.test_gt, gt_depths_path=self.gt_depths_path,
            **self.ds_kwargs,
        )


# ---------------------------------------------------------------------------------------------
# Preprocessed folder format
# ---------------------------------------------------------------------------------------------
class FolderDataModule(DataModuleBase):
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
        eval_protocol: the test protocol (``dcpi.eval``: ``ddad``, ``nuscenes``, ``waymo``,
            ``diml``, ...); ``None``: ``kitti_eigen``.

    The datasets in this format are presets of this class, ``configs/data/<name>.yaml``: DDAD
    (384x640, sparse ``.npz`` GT), nuScenes (288x512, point lists at 1600x900), Waymo (320x480,
    point lists at 1920x1280), DIML (dense ``.npy``, zero-shot).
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
        val_batch_size: int | None = None,
        test_batch_size: int = 1,
        num_workers: int = 4,
        train_split: str | None = None,
        val_split: str | None = None,
        test_split: str | None = None,
        gt_format: Literal["npy", "sparse_npz", "points"] = "npy",
        gt_size: tuple[int, int] | None = None,
        pseudo_depth: str | None = None,
        use_frame_index: bool = True,
        load_gt_extras: bool = False,
        load_test_masks: bool = True,
        test_intrinsics: list[float] | None = None,
        flip_p: float = 0.5,
        jitter_p: float = 0.5,
        allow_missing_neighbors: bool = False,
        seed: int | None = None,
        pin_memory: bool = True,
        check: bool = False,
        eval_protocol: str | None = None,
    ):
        super().__init__(batch_size, val_batch_size, test_batch_size, num_workers, seed, pin_memory, check)
        # not a hyper-parameter: the model's own eval_protocol may differ (it wins), and Lightning
        # refuses to log two different values under one key; the run's config.yaml keeps it
        self.save_hyperparameters(ignore=["eval_protocol"])
        if eval_protocol is not None:
            self.eval_protocol = eval_protocol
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

    def input_size(self) -> tuple[int, int]:
        return int(self.height), int(self.width)

    def make_dataset(self, split: str) -> Dataset | None:
        root = check_dir(self.data_root, "dataset root (data_root)")
        split_file = {"train": self.train_split, "val": self.val_split, "test": self.test_split}[split]
        if split == "val" and split_file is None:
            lists = [p for p in (root / "val.txt", root / "training" / "val.txt") if p.is_file()]
            if not lists:
                self.val_off_reason = f"no val.txt in {root} (nor in {root / 'training'})"
                return None
            from .io import read_text_file

            if not read_text_file(lists[0], "scene list").strip():
                self.val_off_reason = f"empty scene list {lists[0]}"
                return None
        h, w = self.input_size()
        if split == "test":
            return FolderTestDataset(self.data_root, h, w, split_file=split_file, **self.ds_kwargs)
        return FolderDataset(self.data_root, split, h, w, split_file=split_file, **self.ds_kwargs)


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

    ``texture_contrast`` is the generator's (None: its default, 1). A set that exists already is
    checked against every generation parameter given here (``scenes``, ``val_scenes``,
    ``test_scenes``, ``frames``, ``gen_seed``, ``texture_contrast``; None: not checked): a
    different value in its ``meta.json`` is a DatasetError that names the file and the field, and
    nothing is regenerated over it.
    """

    eval_protocol = "synthetic"

    def __init__(
        self,
        data_root: str = DEFAULT_SYNTHETIC_ROOT,
        height: int | None = None,
        width: int | None = None,
        scenes: int | None = None,
        val_scenes: int | None = None,
        test_scenes: int | None = None,
        frames: int | None = None,
        gen_seed: int | None = None,
        texture_contrast: float | None = None,
        generate: bool = False,
        load_gt_extras: bool = True,
        **kwargs,
    ):
        super().__init__(data_root, height=height, width=width, load_gt_extras=load_gt_extras, **kwargs)
        self.save_hyperparameters(ignore=["eval_protocol"])
        self.scenes, self.val_scenes, self.test_scenes = scenes, val_scenes, test_scenes
        self.frames, self.gen_seed = frames, gen_seed
        if texture_contrast is not None and not float(texture_contrast) > 0:
            raise ValueError(f"SyntheticDataModule: texture_contrast must be > 0, got {texture_contrast}")
        self.texture_contrast = None if texture_contrast is None else float(texture_contrast)
        self.generate = bool(generate)

    def _is_default_root(self) -> bool:
        root = Path(self.data_root)
        return os.path.normpath(str(root)) == os.path.normpath(DEFAULT_SYNTHETIC_ROOT) or (
            root.resolve() == Path(DEFAULT_SYNTHETIC_ROOT).resolve())

    def prepare_data(self) -> None:
        from dcpi.data import synthetic  # lazy: the generator is only needed once

        root = Path(self.data_root)
        if root.exists() and not root.is_dir():
            check_dir(root, "synthetic set root (data_root)")  # says what it is instead
        marker = root / synthetic.INCOMPLETE_MARKER
        if root.exists() and (not root.is_dir() or any(root.iterdir())) and not marker.exists():
            self._check_meta(root)
            return
        if not (self.generate or self._is_default_root() or marker.exists()):
            raise DatasetError(
                f"no synthetic set in {root}: to generate one there, set generate: true "
                f"(--data.init_args.generate true) or run `python -m dcpi.data.synthetic --out {root}`; "
                f"only the default folder {DEFAULT_SYNTHETIC_ROOT} is generated without asking",
                root,
            )

        defaults = {"scenes": synthetic.DEFAULT_SCENES, "val_scenes": synthetic.DEFAULT_VAL_SCENES,
                    "test_scenes": synthetic.DEFAULT_TEST_SCENES, "frames": synthetic.DEFAULT_FRAMES,
                    "height": synthetic.DEFAULT_HEIGHT, "width": synthetic.DEFAULT_WIDTH}
        kw: dict = {name: int(default if getattr(self, name) is None else getattr(self, name))
                    for name, default in defaults.items()}
        if self.texture_contrast is not None:
            kw["texture_contrast"] = self.texture_contrast
        log.warning("generating the synthetic set in %s (%s)", root, ", ".join(f"{k}={v}" for k, v in kw.items()))
        seed = synthetic.DEFAULT_SEED if self.gen_seed is None else int(self.gen_seed)
        # progress: first use on a fresh machine shows the generator's progress bar
        synthetic.generate(out=str(root), seed=seed, progress=True, **kw)

    def _check_meta(self, root: Path) -> None:
        """An existing set of this generator must have been made with the parameters asked for
        (the class docstring); a folder without our ``meta.json`` (a set made otherwise) is not
        checked."""
        import json

        meta_path = root / "meta.json"
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            return
        if not isinstance(meta, dict) or meta.get("generator") != "dcpi.data.synthetic":
            return
        from dcpi.data.synthetic.write import meta_mismatches

        want = {"scenes": self.scenes, "val_scenes": self.val_scenes, "test_scenes": self.test_scenes,
                "frames": self.frames, "seed": self.gen_seed, "texture_contrast": self.texture_contrast,
                "purpose": "depth"}  # a set generated for flow pretraining (dcpi.flow) is not a depth set
        # only what the config gives, and only what the meta.json records (or defaults)
        bad = {k: hw for k, hw in meta_mismatches(meta, **{k: v for k, v in want.items() if v is not None}).items()
               if hw[0] is not None}
        if bad:
            field = {"seed": "gen_seed"}
            raise DatasetError(
                f"{meta_path}: the synthetic set there was generated with "
                + ", ".join(f"{k}={h}" for k, (h, _) in bad.items()) + ", but the data config asks for "
                + ", ".join(f"{field.get(k, k)}={w}" for k, (_, w) in bad.items())
                + f"; point data_root at another folder (it is generated there on first use) or "
                f"remove {root} to regenerate it", meta_path)

    def setup(self, stage: str | None = None) -> None:
        self.prepare_data()  # no-op when the set exists
        super().setup(stage)

    def input_size(self) -> tuple[int, int]:
        if self.height is not None and self.width is not None:
            return int(self.height), int(self.width)
        from .folder import find_scene_list, images_in
        from .io import read_image
        from .splits import entry_outside, read_scene_list

        root = Path(self.data_root)
        lst = find_scene_list(root, "train.txt")
        inside = [s for s in read_scene_list(lst) if entry_outside(root / "training", s) is None]
        if not inside:  # (the dataset reports each entry outside, with its line)
            raise DatasetError(f"no scene of scene list {lst} is a folder inside {root / 'training'}", lst)
        d = root / "training" / inside[0]
        names = images_in(d)
        if not names:
            raise DatasetError(f"no images in {d}")
        h, w = read_image(d / names[0]).shape[:2]
        self.height = int(self.height) if self.height is not None else h
        self.width = int(self.width) if self.width is not None else w
        return self.height, self.width


# ---------------------------------------------------------------------------------------------
# Make3D
# ---------------------------------------------------------------------------------------------
class Make3DDataModule(DataModuleBase):
    """Make3D Test134 (zero-shot evaluation only: test / predict loaders)."""

    eval_protocol = "make3d"

    def __init__(
        self,
        data_root: str,
        split_file: str | None = None,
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

    def make_dataset(self, split: str) -> Dataset | None:
        if split != "test":
            return None
        check_dir(self.data_root, "Make3D root (data_root)")
        return Make3DDataset(self.data_root, self.split_file, self.height, self.width, self.crop, MAKE3D_GT_SIZE)

    def train_dataloader(self):
        raise RuntimeError("Make3DDataModule is a test set (zero-shot evaluation); it has no training data")
