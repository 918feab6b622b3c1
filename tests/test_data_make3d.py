"""dcpi.data.make3d: Make3D Test134, its 2:1 centre crop and its laser GT."""
from __future__ import annotations

import cv2
import pytest
import torch

from dcpi.data import DatasetError, Make3DDataset
from tests.datatrees import TEST_KEYS, aa_resize, make_make3d, write_lines


def test_make3d_crop_and_gt(tmp_path):
    root = make_make3d(tmp_path / "m")
    split = write_lines(tmp_path / "test_files.txt", ["n2", "n1"])
    ds = Make3DDataset(str(root), str(split), 12, 24)
    s = ds[0]
    assert TEST_KEYS <= set(s) and s["image"].shape == (3, 12, 24) and s["depth_gt"].shape == (1, 55, 305)
    assert s["depth_gt"][0, 0, 0] == pytest.approx(2.0)  # n2 listed first
    img = cv2.cvtColor(cv2.imread(str(root / "Test134/img-n2.jpg")), cv2.COLOR_BGR2RGB)
    crop = img[20:44]  # 2:1 centre crop of a 48x64 (WxH) image, as rows 710:1562 of 1704x2272
    torch.testing.assert_close(s["image"], aa_resize(crop, 12, 24))
    with pytest.raises(DatasetError) as ei:
        Make3DDataset(str(root), str(write_lines(tmp_path / "bad.txt", ["n3"])))
    assert str(root / "Test134/img-n3.jpg") in str(ei.value)
