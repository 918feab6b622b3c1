"""dcpi.data.loaders: what every DataModule's loaders share (validation switched off, GT sizes in a test batch,
the training seed kept in checkpoints)."""
from __future__ import annotations

import numpy as np
import pytest

from dcpi.data import DatasetError, FolderDataModule, SyntheticDataModule
from tests.datatrees import FH, FW, make_folder


def test_missing_val_txt_warns_once_and_says_there_is_no_validation(tmp_path):
    root = make_folder(tmp_path / "f")
    (root / "val.txt").unlink()
    dm = FolderDataModule(str(root), height=16, width=48, batch_size=2, num_workers=0, load_gt_extras=False)
    with pytest.warns(UserWarning, match=r"no val.txt in .*: validation is switched off") as rec:
        dm.setup("fit")
        dm.setup("validate")
        assert dm.val_dataloader() == []
    assert sum("validation is switched off" in str(w.message) for w in rec) == 1
    assert dm.has_val_set is False and dm.val_has_depth_gt is False
    dm2 = FolderDataModule(str(make_folder(tmp_path / "g")), height=16, width=48, num_workers=0, load_gt_extras=True)
    dm2.setup("fit")
    assert dm2.has_val_set is True and dm2.val_has_depth_gt is True


def test_gt_maps_of_different_sizes_in_one_batch_name_the_samples(tmp_path):
    root = make_folder(tmp_path / "f")
    g = np.zeros((2 * FH, 2 * FW), np.float32)
    g[4, 4] = 7.0
    np.save(root / "testing/depth/000001.npy", g)
    dm = FolderDataModule(str(root), height=16, width=48, num_workers=0, test_batch_size=2,
                          test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    dm.setup("test")
    with pytest.raises(DatasetError, match="depth_gt maps of different sizes in one test batch") as ei:
        next(iter(dm.test_dataloader()))
    msg = str(ei.value)
    assert f"{root / 'testing/color/000000.jpg'}): {FH}x{FW}" in msg
    assert f"{root / 'testing/color/000001.jpg'}): {2 * FH}x{2 * FW}" in msg and "test_batch_size: 1" in msg
    dm1 = FolderDataModule(str(root), height=16, width=48, num_workers=0, test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    dm1.setup("test")
    assert [b["depth_gt"].shape[-2:] for b in dm1.test_dataloader()] == [(FH, FW), (2 * FH, 2 * FW)]


def test_datamodule_keeps_the_checkpoint_seed_across_loader_rebuilds(tiny_synthetic):
    dm = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0, seed=3)
    dm.setup("fit")
    dm.train_dataloader()
    assert dm.state_dict() == {"train_seed": 3}
    other = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0, seed=8)
    other.load_state_dict(dm.state_dict())  # what Lightning does on resume
    other.setup("fit")
    assert other.train_dataloader().sampler.seed == 3 and other.train_dataloader().sampler.seed == 3
