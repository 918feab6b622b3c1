"""Datasets and DataModules of dcpi (the batch contract is in ``docs/batch.md``).

* :mod:`dcpi.data.kitti` -- KITTI raw (Monodepth2 layout), Eigen / improved GT, ``export-gt``.
* :mod:`dcpi.data.folder` -- the preprocessed folder format (DDAD, nuScenes, Waymo,
  preprocessed KITTI, DIML, synthetic).
* :mod:`dcpi.data.make3d` -- Make3D Test134.
* :mod:`dcpi.data.splits` -- split files and scene lists.
* :mod:`dcpi.data.transforms` -- resizing, K scaling, flip, colour jitter.
* :mod:`dcpi.data.datamodules` -- the DataModules (KITTI raw, the folder format with one preset per
  dataset in ``configs/data/``, synthetic, Make3D).
* :mod:`dcpi.data.loaders` -- the loader plumbing all DataModules share.
* :mod:`dcpi.data.sampling` -- the resumable training order and per-sample seeding.
* :mod:`dcpi.data.synthetic` -- the synthetic set generator (a subpackage).

Names are imported lazily (``import dcpi.data.io`` does not pull in Lightning).
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "DatasetError": "io",
    "read_split_file": "splits",
    "read_scene_list": "splits",
    "SplitLine": "splits",
    "SequenceDataset": "base",
    "KittiRawDataset": "kitti",
    "KittiTestDataset": "kitti",
    "KittiCalib": "kitti",
    "generate_depth_map": "kitti",
    "export_gt_depths": "kitti",
    "FolderDataset": "folder",
    "FolderTestDataset": "folder",
    "Make3DDataset": "make3d",
    "worker_init_fn": "sampling",
    "KittiDataModule": "datamodules",
    "FolderDataModule": "datamodules",
    "SyntheticDataModule": "datamodules",
    "Make3DDataModule": "datamodules",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'dcpi.data' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
