"""dcpi.data.io: the readers every dataset reads through (images, text files, calibration, GT depth).
Bad input never passes silently: each case is an error (or, where the data stays usable, a warning)
that names the file."""
from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import torch

from dcpi.data import DatasetError, FolderDataset, FolderTestDataset, KittiRawDataset
from dcpi.data.io import DataWarning, read_image, read_intrinsics_txt, read_kitti_calib
from dcpi.data.splits import read_scene_list, read_split_file
from tests.datatrees import DATE, FH, FOLDER, FW, make_folder, make_kitti, texture, write_lines


def _truncate(path, keep=0.6):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


# ---------------------------------------------------------------------------------------------
# images
# ---------------------------------------------------------------------------------------------


def test_truncated_jpeg_is_an_error_naming_the_file_in_train_and_test(tmp_path):
    root = make_folder(tmp_path / "f")
    bad = root / "training/scene_b/000001.jpg"
    _truncate(bad)
    assert cv2.imread(str(bad)) is not None  # OpenCV alone decodes the cut-short file (half grey)
    with pytest.raises(DatasetError, match="truncated image") as ei:
        FolderDataset(str(root), "val", FH, FW)[0]
    assert str(bad) in str(ei.value) and ei.value.path == str(bad)
    tbad = root / "testing/color/000001.jpg"
    _truncate(tbad, 0.5)
    ds = FolderTestDataset(str(root), FH, FW, test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    ds[0]
    with pytest.raises(DatasetError, match="truncated image") as ei:
        ds[1]
    assert str(tbad) in str(ei.value)


def test_truncated_png_and_empty_image_name_the_file(tmp_path):
    img = texture(np.random.default_rng(0), 20, 30)
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), img)
    assert read_image(p).shape == (20, 30, 3)
    _truncate(p, 0.7)
    with pytest.raises(DatasetError, match="truncated image .*IEND") as ei:
        read_image(p)
    assert str(p) in str(ei.value)
    e = tmp_path / "empty.jpg"
    e.write_bytes(b"")
    with pytest.raises(DatasetError, match="empty image file") as ei:
        read_image(e)
    assert str(e) in str(ei.value)


def test_complete_jpegs_with_padding_or_trailing_data_still_load(tmp_path):
    img = texture(np.random.default_rng(1), 24, 40)
    p = tmp_path / "a.jpg"
    cv2.imwrite(str(p), img)
    ref = read_image(p)
    data = p.read_bytes()
    assert data.endswith(b"\xff\xd9")
    for name, blob in (("padded.jpg", data + b"\x00" * 7), ("trailer.jpg", data + b"EXTRA-CAMERA-DATA")):
        (tmp_path / name).write_bytes(blob)
        np.testing.assert_array_equal(read_image(tmp_path / name), ref)
    # a cut-short file with extra bytes appended is still caught (by the decoder check)
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2] + b"junk")
    with pytest.raises(DatasetError, match="truncated"):
        read_image(tmp_path / "cut.jpg")


# ---------------------------------------------------------------------------------------------
# GT depth
# ---------------------------------------------------------------------------------------------


def test_nan_and_inf_in_gt_depth_warn_with_file_and_fraction(tmp_path):
    root = make_folder(tmp_path / "f")
    p = root / "testing/depth/000001.npy"
    g = np.full((FH, FW), 10.0, np.float32)
    g.flat[: FH * FW // 4] = np.nan
    g.flat[-FH * FW // 4:] = np.inf
    np.save(p, g)
    ds = FolderTestDataset(str(root), FH, FW, test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    with pytest.warns(DataWarning, match="50.00% of the depth values are NaN or inf") as rec:
        s = ds[1]
    assert str(p) in str(rec[0].message)
    assert torch.count_nonzero(s["depth_gt"]) == FH * FW // 2  # still invalid (0), as before
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        ds[0]  # a clean map warns nothing


def test_unusable_test_gt_is_an_error_naming_the_file(tmp_path):
    root = make_folder(tmp_path / "f")
    ds = FolderTestDataset(str(root), FH, FW, test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    p = root / "testing/depth/000000.npy"
    np.save(p, np.zeros((FH, FW), np.float32))
    with pytest.raises(DatasetError, match="no valid depth") as ei:
        ds[0]
    assert str(p) in str(ei.value)
    kitti_png = np.zeros((FH, FW), np.uint16)
    kitti_png[5:10] = 256 * 15  # 15 m stored as a KITTI png (x256), read as metres
    np.save(p, kitti_png)
    with pytest.raises(DatasetError, match="x 256") as ei:
        ds[0]
    assert str(p) in str(ei.value)


# ---------------------------------------------------------------------------------------------
# calibration and text encodings
# ---------------------------------------------------------------------------------------------


def test_nan_in_calibration_files_names_the_file(tmp_path):
    root = make_kitti(tmp_path / "k")
    calib = root / DATE / "calib_cam_to_cam.txt"
    text = calib.read_text()
    lines = text.splitlines()
    k = next(i for i, l in enumerate(lines) if l.startswith("P_rect_02:"))
    lines[k] = "P_rect_02: 5.0e+01 0.0 nan 0.0 0.0 5.0e+01 2.0e+01 0.0 0.0 0.0 1.0 0.0"
    calib.write_text("\n".join(lines) + "\n")
    split = write_lines(tmp_path / "s.txt", [f"{FOLDER} 1 l"])
    with pytest.raises(DatasetError, match=rf"line {k + 1}: 'P_rect_02' has NaN") as ei:
        KittiRawDataset(str(root), str(split), "train", 16, 48)
    assert str(calib) in str(ei.value)
    cam = tmp_path / "cam.txt"
    cam.write_text("40 0 nan\n0 40 11.5\n0 0 1\n")
    with pytest.raises(DatasetError, match="1 of 9 value.s. are NaN or inf") as ei:
        read_intrinsics_txt(cam)
    assert str(cam) in str(ei.value)


def test_text_files_with_a_bom_are_read_and_other_encodings_name_the_file(tmp_path):
    lines = [f"{FOLDER} 0000000001 l", f"{FOLDER} 2 r"]
    text = "\n".join(lines) + "\n"
    ref = read_split_file(write_lines(tmp_path / "plain.txt", lines))
    for name, blob in (("bom8.txt", b"\xef\xbb\xbf" + text.encode()), ("bom16.txt", text.encode("utf-16"))):
        (tmp_path / name).write_bytes(blob)
        assert read_split_file(tmp_path / name) == ref
    (tmp_path / "scenes.txt").write_bytes("scene_a\r\nscene_b\r\n".encode("utf-16"))
    assert read_scene_list(tmp_path / "scenes.txt") == ["scene_a", "scene_b"]
    nobom = tmp_path / "utf16le.txt"
    nobom.write_bytes(text.encode("utf-16-le"))
    with pytest.raises(DatasetError, match="NUL bytes") as ei:
        read_split_file(nobom)
    assert str(nobom) in str(ei.value)
    latin = tmp_path / "calib.txt"
    latin.write_bytes("calib_time: 09-Jan-2012 13:57:47 \xb0C\nS_00: 1 2\n".encode("latin-1"))
    with pytest.raises(DatasetError, match="not utf-8 text") as ei:
        read_kitti_calib(latin)
    assert str(latin) in str(ei.value)
    cam = tmp_path / "cam.txt"
    cam.write_bytes(b"\xef\xbb\xbf40 0 39.5\n0 40 11.5\n0 0 1\n")
    assert read_intrinsics_txt(cam)[0, 0] == 40.0
