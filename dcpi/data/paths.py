"""The data paths of a depth DataModule's config, checked before anything is built.

A run whose data are not there should say so before it builds (and possibly downloads) any
network, and a run that lacks both the data and the weights should say both at once (the CLI
joins this check's problems with an error of the model's construction). This reads only the
resolved ``data.init_args`` of a config: it opens nothing, it only asks whether each path a
DataModule would read exists, and whether a folder is a folder.

What a DataModule reads when it is set up (every frame, split line and calibration file) is the
data check's job (``dcpi check``, :mod:`dcpi.data.check`); this is the cheap part of it that can
run first.
"""
from __future__ import annotations

import importlib
import os
from collections.abc import Mapping
from typing import Any

__all__ = ["data_path_problems", "FOLDER_FIELDS", "FILE_OR_FOLDER_FIELDS"]

#: init arguments that name a folder
FOLDER_FIELDS = ("data_root", "split_dir", "test_split_dir")
#: init arguments that name a file (a split list, exported GT); a folder is refused too
FILE_OR_FOLDER_FIELDS = ("train_split", "val_split", "test_split", "split_file", "gt_depths_path")


def _data_module_class(class_path: str) -> type | None:
    mod, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError, ValueError):
        return None  # jsonargparse reports the class itself
    return cls if isinstance(cls, type) else None


def data_path_problems(data_cfg: Mapping[str, Any] | None, key: str = "data") -> list[str]:
    """One sentence per path of ``data_cfg`` (``{"class_path": ..., "init_args": {...}}``) that a
    run could not read: missing, or a file where a folder is wanted (and the reverse)."""
    if not data_cfg or not hasattr(data_cfg, "get"):
        return []
    from .datamodules import SyntheticDataModule
    from .loaders import DataModuleBase

    cls = _data_module_class(str(data_cfg.get("class_path") or ""))
    if cls is None or not issubclass(cls, DataModuleBase):
        return []  # another kind of DataModule (e.g. dcpi.flow's): its fields may mean other things
    generates = issubclass(cls, SyntheticDataModule)  # makes a missing data_root itself
    args = data_cfg.get("init_args") or {}
    problems: list[str] = []
    for field in (*FOLDER_FIELDS, *FILE_OR_FOLDER_FIELDS):
        value = args.get(field) if hasattr(args, "get") else None
        if not isinstance(value, (str, os.PathLike)) or not str(value):
            continue
        path = os.fspath(value)
        name = f"{key}.init_args.{field}"
        want_folder = field in FOLDER_FIELDS
        if os.path.isdir(path):
            if not want_folder:
                problems.append(f"{name} {path} is a folder, not a file")
        elif os.path.exists(path):
            if want_folder:
                problems.append(f"{name} {path} is a file, not a folder")
        elif not (field == "data_root" and generates):
            problems.append(f"{name} {path} does not exist ({os.path.abspath(path)})")
    return problems
