"""Bad input never passes silently (issue 18, data and evaluation side): each case is an error
(or, where the data stays usable, a warning) that names the file, sample or field."""
from __future__ import annotations

import logging
import warnings

import cv2
import numpy as np
import pytest
import torch

from dcpi.data import (
    DatasetError,
    FolderDataModule,
    FolderDataset,
    FolderTestDataset,
    KittiRawDataset,
    KittiTestDataset,
    SyntheticDataModule,
    export_gt_depths,
)
from dcpi.data.io import DataWarning, read_image, read_intrinsics_txt, read_kitti_calib, read_velodyne
from dcpi.data.splits import read_scene_list, read_split_file
from dcpi.eval import DepthEvaluator, EvalInputError, evaluate_saved_predictions
from tests.datatrees import DATE, FH, FOLDER, FOLDER_K, FW, VELO_POINTS, make_folder, make_kitti, texture, write_lines


@pytest.fixture(scope="module")
def synthetic_root(tiny_synthetic):
    return tiny_synthetic  # tests/conftest.py; the test that removes files works on a copy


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
# frames missing from a scene (scene-list mode)
# ---------------------------------------------------------------------------------------------
def test_frame_missing_from_the_middle_of_a_scene_names_scene_and_frame(tmp_path, caplog):
    root = make_folder(tmp_path / "f")
    assert len(FolderDataset(str(root), "train", FH, FW)) == 4 + 2
    (root / "training/scene_a/000003.jpg").unlink()
    (root / "training/scene_b/000001.jpg").unlink()
    with pytest.raises(DatasetError) as ei:
        FolderDataset(str(root), "train", FH, FW)
    msg = str(ei.value)
    # both scenes are reported, each with its missing frame
    assert str(root / "training/scene_a") in msg and "000003.jpg missing between 000002.jpg and 000004.jpg" in msg
    assert str(root / "training/scene_b") in msg and "000001.jpg missing" in msg
    assert len(ei.value.problems) == 2
    # allow_missing_neighbors: the snippets that would bridge the gap are left out
    with caplog.at_level(logging.WARNING):
        ds = FolderDataset(str(root), "train", FH, FW, allow_missing_neighbors=True, augment=False)
    assert "bridge a missing frame" in caplog.text
    # scene_a 0,1,2,4,5: targets 1 (0,1,2) only; 2 (1,2,4) and 4 (2,4,5) bridge; scene_b 0,2,3: none
    assert [names for _, names, _ in ds.samples] == [["000001.jpg", "000000.jpg", "000002.jpg"]]


def test_missing_frame_in_the_synthetic_set_and_missing_gt_extras(synthetic_root, tmp_path):
    import shutil

    root = tmp_path / "set"
    shutil.copytree(synthetic_root, root)
    (root / "training/train_000/000002.jpg").unlink()
    dm = SyntheticDataModule(str(root), num_workers=0)
    with pytest.raises(DatasetError, match="000002.jpg missing between 000001.jpg and 000003.jpg") as ei:
        dm.setup("fit")
    assert str(root / "training/train_000") in str(ei.value)
    shutil.rmtree(root)
    shutil.copytree(synthetic_root, root)
    gone = root / "training/train_000/depth/000002.npy"
    gone.unlink()
    with pytest.raises(DatasetError, match="missing GT") as ei:
        SyntheticDataModule(str(root), num_workers=0).setup("fit")
    assert str(gone) in str(ei.value)


def test_frame_names_that_do_not_sort_numerically_are_an_error(tmp_path):
    d = tmp_path / "r/training/s"
    d.mkdir(parents=True)
    np.savetxt(d / "cam.txt", FOLDER_K)
    for i in (1, 2, 9, 10, 11):
        cv2.imwrite(str(d / f"{i}.jpg"), texture(np.random.default_rng(i), FH, FW))
    write_lines(tmp_path / "r/train.txt", ["s"])
    with pytest.raises(DatasetError, match="zero-pad") as ei:
        FolderDataset(str(tmp_path / "r"), "train", FH, FW)
    assert "(11.jpg sorts before 2.jpg)" in str(ei.value)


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


def test_score_rejects_unusable_gt_and_explains_out_of_range(tmp_path):
    pred = np.full((2, 8, 24), 0.1, np.float32)
    ok = np.full((8, 24), 10.0, np.float32)
    png = (ok * 256).astype(np.uint16)
    np.savez(tmp_path / "gt.npz", data=np.stack([ok, png]))
    with pytest.raises(EvalInputError, match=r"GT item 1 from .*gt.npz is unusable: implausible depths"):
        evaluate_saved_predictions(pred, str(tmp_path / "gt.npz"), "kitti_eigen")
    with pytest.raises(EvalInputError, match="GT item 0 .* no valid depth"):
        evaluate_saved_predictions(pred, [np.zeros((8, 24)), ok], "kitti_eigen")
    far = np.full((8, 24), 120.0, np.float32)
    why = r"sample 1: no valid GT pixel .*GT depths span 120\.\.120; the protocol keeps depths in \(0.001, 80\)"
    with pytest.warns(UserWarning, match=why):
        evaluate_saved_predictions(pred, [ok, far], "kitti_eigen")


# ---------------------------------------------------------------------------------------------
# score: predictions
# ---------------------------------------------------------------------------------------------
def _gts(n=3, hw=(40, 120)):
    rng = np.random.default_rng(0)
    return [rng.uniform(2, 60, hw).astype(np.float32) for _ in range(n)]


def test_score_rejects_wrong_aspect_ratio_and_transposed_predictions():
    gts = _gts()
    good = np.full((3, 16, 48), 0.2, np.float32)
    evaluate_saved_predictions(good, gts, "kitti_eigen")
    with pytest.raises(EvalInputError, match=r"sample 0: prediction of 16x16 .*aspect ratios are more than 15% apart"):
        evaluate_saved_predictions(np.full((3, 16, 16), 0.2, np.float32), gts, "kitti_eigen")
    with pytest.raises(EvalInputError, match=r"sample 0: prediction of 48x16 .*transposed"):
        evaluate_saved_predictions(np.full((3, 48, 16), 0.2, np.float32), gts, "kitti_eigen")
    # zero-shot protocols (another dataset's input size) only reject a transposed prediction
    gt = [np.full((40, 60), 5.0, np.float32)]
    evaluate_saved_predictions(np.full((1, 16, 48), 0.2, np.float32), gt, "diml")
    with pytest.raises(EvalInputError, match="transposed"):
        evaluate_saved_predictions(np.full((1, 48, 16), 0.2, np.float32), gt, "diml")


@pytest.mark.parametrize("value,kind,match", [
    (0.0, "disp", "zero, infinite or NaN at 1 of"),
    (np.inf, "disp", "zero, infinite or NaN at 1 of"),
    (0.0, "depth", "zero, infinite or NaN"),
    (np.nan, "disp", "NaN value"),
])
def test_score_rejects_zero_and_infinite_predictions_before_clamping(value, kind, match):
    gts = _gts(hw=(16, 48))
    pred = np.full((3, 16, 48), 0.2 if kind == "disp" else 5.0, np.float32)
    pred[2, 8, 24] = value
    with pytest.raises(EvalInputError, match=rf"sample 2: .*{match}"):
        evaluate_saved_predictions(pred, gts, "kitti_eigen", kind=kind)


def test_score_rejects_negative_disparities():
    gts = _gts(hw=(16, 48))
    pos = np.random.default_rng(1).uniform(0.05, 0.5, (3, 16, 48)).astype(np.float32)
    evaluate_saved_predictions(pos, gts, "kitti_eigen")
    neg = pos.copy()
    neg[1] *= -1  # median scaling would flip the sign back and score it like pos[1]
    with pytest.raises(EvalInputError, match="sample 1: the prediction has 768 negative value"):
        evaluate_saved_predictions(neg, gts, "kitti_eigen")
    ev = DepthEvaluator("kitti_eigen")
    with pytest.raises(ValueError, match="sample 0: .*negative"):
        ev.add_sample(-pos[0], gts[0])


# ---------------------------------------------------------------------------------------------
# KITTI: velodyne and calibration
# ---------------------------------------------------------------------------------------------
def test_empty_and_cut_short_velodyne_files_name_the_file(tmp_path):
    root = make_kitti(tmp_path / "k")
    split = write_lines(tmp_path / "test_files.txt", [f"{FOLDER} 2 l"])
    velo = root / FOLDER / "velodyne_points/data/0000000002.bin"
    data = velo.read_bytes()
    assert len(data) == 16 * len(VELO_POINTS)
    export_gt_depths(root, split, tmp_path / "ok.npz")
    for blob, match in ((b"", "empty velodyne file"), (data + b"\x01\x02", "not a multiple of 16")):
        velo.write_bytes(blob)
        with pytest.raises(DatasetError, match=match) as ei:
            export_gt_depths(root, split, tmp_path / "gt.npz")
        assert str(velo) in str(ei.value)
        with pytest.raises(DatasetError, match=match):
            KittiTestDataset(str(root), str(split), 16, 48, gt="velodyne")[0]
    velo.write_bytes(data[:32] + data[32:48])  # a whole number of points: fine
    assert read_velodyne(velo).shape == (3, 4)
    np.asarray([[-5.0, 0.0, 0.0, 0.5]], np.float32).tofile(velo)  # one point, behind: an all-zero GT map
    with pytest.raises(DatasetError, match="unusable test GT .*no valid depth") as ei:
        export_gt_depths(root, split, tmp_path / "gt.npz")
    assert str(velo) in str(ei.value)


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


# ---------------------------------------------------------------------------------------------
# text encodings
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# DataModules: validation switched off, GT sizes in a batch
# ---------------------------------------------------------------------------------------------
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
