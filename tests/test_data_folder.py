"""dcpi.data.folder: the preprocessed folder format (snippets, frame index, split-file mode, test GT formats)
and its bad input, each case a tiny dataset in the real on-disk layout (``tests.datatrees.make_folder``)
with one thing broken: each is an error naming the file, or a warning where the data stays usable."""
from __future__ import annotations

import logging
import os
from pathlib import Path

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
    Make3DDataset,
)
from dcpi.data.check import check_data
from dcpi.geometry import scale_intrinsics
from tests.datatrees import (
    CX2,
    CY2,
    DATE,
    F2,
    FH,
    FOLDER,
    FOLDER_K,
    FW,
    TEST_K,
    TEST_KEYS,
    data_warnings,
    fmt_numbers,
    folder_dm,
    make_folder,
    make_kitti,
    make_make3d,
    restore_at,
    texture,
    warnings_of,
    write_lines,
)

# ---------------------------------------------------------------------------------------------
# snippets and test GT
# ---------------------------------------------------------------------------------------------


def test_folder_snippets_frame_index_and_pseudo_depth(tmp_path):
    root = make_folder(tmp_path / "f")
    ds = FolderDataset(str(root), "train", 16, 40, pseudo_depth="leres_depth", augment=False)
    assert len(ds) == (6 - 2) + (4 - 2)  # the ends of each sequence are not targets
    s = ds[0]
    assert s["pseudo_depth"].shape == (1, 16, 40) and s["pseudo_depth"].min() > 0
    torch.testing.assert_close(s["K"], scale_intrinsics(torch.tensor(FOLDER_K, dtype=torch.float32), 40 / FW, 16 / FH))
    np.savetxt(root / "training/scene_a/frame_index.txt", [0, 2, 4, 5], fmt="%d")
    ds_fi = FolderDataset(str(root), "train", FH, FW, augment=False)
    assert len(ds_fi) == (4 - 2) + (4 - 2)
    d = root / "training/scene_a"
    ref = [cv2.cvtColor(cv2.imread(str(d / f"{i:06d}.jpg")), cv2.COLOR_BGR2RGB) for i in (2, 0, 4)]
    torch.testing.assert_close(ds_fi[0]["frames"], torch.from_numpy(np.stack(ref)).permute(0, 3, 1, 2).float() / 255)
    # split-file mode: frames by number, neighbours = frame +- stride
    split = write_lines(tmp_path / "train_files.txt", ["scene_a 000003 l", "scene_b 2 l"])
    ds_sp = FolderDataset(str(root), "train", FH, FW, split_file=str(split), stride=2, frame_ids=[0, -1], augment=False)
    assert len(ds_sp) == 2 and ds_sp[0]["frame_ids"].tolist() == [0, -2]
    ref = [cv2.cvtColor(cv2.imread(str(d / f"{i:06d}.jpg")), cv2.COLOR_BGR2RGB) for i in (3, 1)]
    torch.testing.assert_close(ds_sp[0]["frames"], torch.from_numpy(np.stack(ref)).permute(0, 3, 1, 2).float() / 255)
    bad = write_lines(tmp_path / "bad_files.txt", ["scene_a 000003 l", "scene_a 000004 l", "scene_b 2 l"])
    with pytest.raises(DatasetError, match="missing neighbour") as ei:
        FolderDataset(str(root), "train", FH, FW, split_file=str(bad), stride=2)
    assert str(root / "training/scene_a/000006.jpg") in str(ei.value)
    assert str(root / "training/scene_b/000004.jpg") in str(ei.value)


@pytest.mark.parametrize("fmt", ["npy", "sparse_npz", "points"])
def test_folder_test_gt_formats(tmp_path, fmt):
    gt_hw = (48, 160) if fmt == "points" else (FH, FW)
    root = make_folder(tmp_path / fmt, fmt, gt_hw=gt_hw)
    ds = FolderTestDataset(str(root), 16, 40, gt_format=fmt, gt_size=gt_hw if fmt == "points" else None,
                       test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    s = ds[1]
    assert TEST_KEYS <= set(s) and s["image"].shape == (3, 16, 40) and s["depth_gt"].shape == (1, *gt_hw)
    d = s["depth_gt"][0]
    assert d[3, 5] == 5.5 and d[gt_hw[0] - 1, gt_hw[1] - 2] == 30.0
    if fmt == "points":  # (5.2,3.4) and (5.0,2.6) both land on pixel (3,5): the nearest (5.5) wins
        assert torch.count_nonzero(d) == 2
    K_src = torch.tensor([[0.5 * FW, 0, 0.5 * FW], [0, 1.6 * FH, 0.5 * FH], [0, 0, 1]])
    torch.testing.assert_close(s["K"], scale_intrinsics(K_src, 40 / FW, 16 / FH))


def test_train_and_test_datasets_are_separate_classes(tmp_path, kitti_root):
    """docs/batch.md: train/val samples and test samples have different contracts, so each has
    its class (FolderDataset / FolderTestDataset, KittiRawDataset / KittiTestDataset)."""
    root = make_folder(tmp_path / "f")
    train, test = FolderDataset(str(root), "train", 16, 48), FolderTestDataset(str(root), 16, 48)
    assert {"frames", "frames_aug", "K_scales"} <= set(train[0]) and "image" not in train[0]
    with pytest.warns(UserWarning, match="nominal K"):
        assert {"image", "depth_gt"} <= set(test[0]) and "frames" not in test[0]
    with pytest.raises(ValueError, match="FolderTestDataset"):
        FolderDataset(str(root), "test", 16, 48)
    split = write_lines(tmp_path / "k" / "test_files.txt", [f"{FOLDER} 2 l"])
    assert "depth_gt" in KittiTestDataset(str(kitti_root), str(split), 16, 48)[0]
    with pytest.raises(ValueError, match="KittiTestDataset"):
        KittiRawDataset(str(kitti_root), str(split), "test")


# ---------------------------------------------------------------------------------------------
# bad input: each raises a DatasetError naming the file
# ---------------------------------------------------------------------------------------------


def test_corrupt_image_names_the_file(tmp_path):
    root = make_folder(tmp_path / "f")
    bad = root / "training/scene_b/000002.jpg"
    bad.write_bytes(b"not a jpeg at all")
    ds = FolderDataset(str(root), "val", FH, FW)
    with pytest.raises(DatasetError, match="cannot decode image") as ei:
        ds[0]
    assert str(bad) in str(ei.value)


def test_malformed_cam_txt_and_calibration(tmp_path):
    root = make_folder(tmp_path / "f")
    cam = root / "training/scene_b/cam.txt"
    cam.write_text("40 0 39.5\n0 40\n")
    with pytest.raises(DatasetError, match="expected 9 numbers") as ei:
        FolderDataset(str(root), "val", FH, FW)
    assert str(cam) in str(ei.value)
    cam.write_text("40 0 39.5\n0 40 x\n0 0 1\n")
    with pytest.raises(DatasetError, match="non-numeric") as ei:
        FolderDataset(str(root), "val", FH, FW)
    assert str(cam) in str(ei.value)

    kroot = tmp_path / "k"
    make_kitti(kroot, n_frames=3)
    split = write_lines(tmp_path / "s.txt", [f"{FOLDER} 1 l"])
    calib = kroot / DATE / "calib_cam_to_cam.txt"
    text = calib.read_text()
    p_rect_02 = fmt_numbers([[F2, 0, CX2, 0], [0, F2, CY2, 0], [0, 0, 1, 0]])
    bad = text.replace(f"P_rect_02: {p_rect_02}", "P_rect_02: 5.0e+01 0.0 6.0e+01")
    assert bad != text
    calib.write_text(bad)
    with pytest.raises(DatasetError, match="P_rect_02") as ei:
        KittiRawDataset(str(kroot), str(split), "train", 16, 48)
    assert str(calib) in str(ei.value)
    calib.write_text(text + "garbage line without colon\n")
    with pytest.raises(DatasetError, match="line") as ei:
        KittiRawDataset(str(kroot), str(split), "train", 16, 48)
    assert str(calib) in str(ei.value)
    calib.write_text(text)
    velo = kroot / DATE / "calib_velo_to_cam.txt"
    velo.write_text("calib_time: 15-Mar-2012 11:37:16\nR: 1 0 0 0 1 0 0 0\nT: 0 0 0\n")
    (kroot / FOLDER / "velodyne_points/data").mkdir(parents=True, exist_ok=True)
    np.zeros((1, 4), np.float32).tofile(kroot / FOLDER / "velodyne_points/data/0000000001.bin")
    with pytest.raises(DatasetError, match="'R'") as ei:
        KittiTestDataset(str(kroot), str(split), 16, 48, gt="velodyne")[0]
    assert str(velo) in str(ei.value)


def test_gt_of_the_wrong_size_names_the_file(tmp_path):
    root = make_folder(tmp_path / "p", "points", gt_hw=(48, 160))
    bad = root / "testing/depth/000001.npy"
    np.save(bad, np.zeros((5, 2)))
    ds = FolderTestDataset(str(root), 16, 40, gt_format="points", gt_size=(48, 160))
    ds[0]
    with pytest.raises(DatasetError, match=r"\(N,3\)") as ei:
        ds[1]
    assert str(bad) in str(ei.value)
    root = make_folder(tmp_path / "d", "npy")
    ds = FolderTestDataset(str(root), 16, 40, gt_format="npy", gt_size=(FH + 1, FW))
    with pytest.raises(DatasetError, match="gt_size") as ei:
        ds[0]
    assert str(root / "testing/depth/000000.npy") in str(ei.value)
    np.save(root / "testing/depth/000001.npy", np.zeros((FW, FH), np.float32))  # transposed
    with pytest.raises(DatasetError, match="aspect ratio") as ei:
        FolderTestDataset(str(root), 16, 40, gt_format="npy")[1]
    assert str(root / "testing/depth/000001.npy") in str(ei.value)
    m = make_make3d(tmp_path / "m")
    from scipy.io import savemat

    savemat(m / "Gridlaserdata/depth_sph_corr-n2.mat", {"Position3DGrid": np.zeros((55, 30, 4))})
    with pytest.raises(DatasetError, match="expected 55x305") as ei:
        Make3DDataset(str(m))[1]
    assert "depth_sph_corr-n2.mat" in str(ei.value)


def test_empty_splits_name_the_file(tmp_path, kitti_root):
    root = make_folder(tmp_path / "f")
    (root / "train.txt").write_text("\n\n")
    with pytest.raises(DatasetError, match="empty scene list") as ei:
        FolderDataset(str(root), "train", FH, FW)
    assert str(root / "train.txt") in str(ei.value)
    write_lines(root / "val.txt", ["empty_scene"])
    (root / "training/empty_scene").mkdir()
    np.savetxt(root / "training/empty_scene/cam.txt", FOLDER_K)
    with pytest.raises(DatasetError, match="no training snippets") as ei:
        FolderDataset(str(root), "val", FH, FW)
    assert str(root / "val.txt") in str(ei.value)
    empty = write_lines(tmp_path / "empty_files.txt", [])
    with pytest.raises(DatasetError, match="empty split") as ei:
        KittiRawDataset(str(kitti_root), str(empty), "train")
    assert str(empty) in str(ei.value)
    for p in (root / "testing/color").iterdir():
        p.unlink()
    with pytest.raises(DatasetError, match="empty test set") as ei:
        FolderTestDataset(str(root), FH, FW)
    assert str(root / "testing/color") in str(ei.value)


# ---------------------------------------------------------------------------------------------
# cam.txt that does not fit the stored images
# ---------------------------------------------------------------------------------------------


def test_a_scene_resized_without_its_cam_txt_warns_in_training_and_in_the_check(tmp_path):
    root = make_folder(tmp_path / "f")
    dm = folder_dm(root, batch_size=2)
    assert check_data(dm) == []
    big = restore_at(root / "training/scene_a", 2.0)
    small = restore_at(root / "training/scene_b", 0.5)
    assert big == (2 * FH, 2 * FW) and small == (FH // 2, FW // 2)
    cam_a, cam_b = root / "training/scene_a/cam.txt", root / "training/scene_b/cam.txt"
    # the check reports each scene once, naming its cam.txt and the stored size
    warns = warnings_of(check_data(dm))
    assert set(warns) == {str(cam_a), str(cam_b)}, warns
    assert f"{2 * FH}x{2 * FW} (HxW)" in warns[str(cam_a)] and "without rescaling K" in warns[str(cam_a)]
    assert f"{FH // 2}x{FW // 2} (HxW)" in warns[str(cam_b)]
    # a training run warns too (the training loader), once per scene, and goes on with K as stored
    dm.setup("fit")
    loader = dm.train_dataloader()
    batches, msgs = data_warnings(lambda: list(loader))
    assert len(batches) == len(dm.train_set) // dm.batch_size
    assert sorted(m.split(" do not fit")[0] for m in msgs) == [f"intrinsics {cam_a}", f"intrinsics {cam_b}"], msgs
    assert all("K is used as it is" in m for m in msgs)
    _, again = data_warnings(lambda: [dm.train_set[i] for i in range(len(dm.train_set))])
    assert again == []  # once per cam.txt and size


def test_a_test_cam_file_that_does_not_fit_the_test_images_is_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    np.savetxt(root / "testing/cam.txt", FOLDER_K * [[2], [2], [1]])  # K of images at 2x
    ds = FolderTestDataset(str(root), FH, FW)
    _, msgs = data_warnings(lambda: ds[0])
    assert len(msgs) == 1 and str(root / "testing/cam.txt") in msgs[0] and f"{FH}x{FW}" in msgs[0]
    assert str(root / "testing/cam.txt") in warnings_of(check_data(FolderDataModule(str(root), 16, 48, num_workers=0),
                                                                    stages=("test",)))


# ---------------------------------------------------------------------------------------------
# duplicate lines of split files and scene lists, scenes shorter than a snippet
# ---------------------------------------------------------------------------------------------


def test_a_duplicate_scene_list_line_is_dropped_with_a_warning_and_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    clean = len(FolderDataset(str(root), "train", FH, FW))
    lst = write_lines(root / "train.txt", ["scene_a", "scene_b", "", "scene_a/"])
    ds, msgs = data_warnings(lambda: FolderDataset(str(root), "train", FH, FW))
    assert len(ds) == clean  # scene_a is not counted twice
    assert len(msgs) == 1 and str(lst) in msgs[0] and "dropped" in msgs[0]
    assert "line 4 ('scene_a/') repeats line 1 ('scene_a')" in msgs[0]
    warns = warnings_of(check_data(folder_dm(root), stages=("fit",)))
    assert "line 4" in warns[str(lst)] and "line 1" in warns[str(lst)]


def test_duplicate_split_file_lines_are_dropped_with_a_warning_and_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    split = write_lines(tmp_path / "train_files.txt",
                        ["scene_a 1 l", "scene_a 2 l", "scene_b 2 l", "scene_a 000001 l", "scene_a 2 r"])
    ds, msgs = data_warnings(lambda: FolderDataset(str(root), "train", FH, FW, split_file=str(split)))
    assert len(ds) == 3 and [d.name for d, *_ in ds.samples] == ["scene_a", "scene_a", "scene_b"]
    assert len(msgs) == 1 and str(split) in msgs[0] and "2 duplicate line(s) dropped" in msgs[0]
    assert "line 4 ('scene_a 000001 l') repeats line 1 ('scene_a 1 l')" in msgs[0]
    assert "line 5 ('scene_a 2 r') repeats line 2" in msgs[0]  # the side reads the same frame here
    warns = warnings_of(check_data(folder_dm(root, train_split=str(split)), stages=("fit",)))
    assert "line 4" in warns[str(split)] and "line 1" in warns[str(split)]
    test_split = write_lines(tmp_path / "test_files.txt", ["color 000000 l", "color 1 l", "color 0 l"])
    ts, msgs = data_warnings(lambda: FolderTestDataset(str(root), FH, FW, split_file=str(test_split),
                                                        test_intrinsics=TEST_K))
    assert len(ts) == 2 and len(msgs) == 1 and "line 3 ('color 0 l') repeats line 1" in msgs[0]


def test_a_scene_shorter_than_a_snippet_warns_with_its_frame_count_and_is_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    short = root / "training/scene_c"
    short.mkdir()
    np.savetxt(short / "cam.txt", FOLDER_K)
    for i in range(2):
        (short / f"{i:06d}.jpg").write_bytes((root / f"training/scene_a/{i:06d}.jpg").read_bytes())
    write_lines(root / "train.txt", ["scene_a", "scene_b", "scene_c"])
    ds, msgs = data_warnings(lambda: FolderDataset(str(root), "train", FH, FW))
    assert len(ds) == 4 + 2
    assert len(msgs) == 1 and str(short) in msgs[0] and "2 frame(s)" in msgs[0] and "the 3 a snippet spans" in msgs[0]
    warns = warnings_of(check_data(folder_dm(root), stages=("fit",)))
    assert "2 frame(s)" in warns[str(short)]
    # with stride 2 a snippet spans 5 frames: scene_b (4 frames) is short as well
    ds, msgs = data_warnings(lambda: FolderDataset(str(root), "train", FH, FW, stride=2))
    assert len(ds) == 6 - 4
    assert sorted(m.split(" has ")[0] for m in msgs) == [f"scene {root / 'training/scene_b'}", f"scene {short}"]
    assert any("4 frame(s)" in m and "the 5 a snippet spans" in m and "stride 2" in m for m in msgs), msgs


# ---------------------------------------------------------------------------------------------
# split entries outside data_root
# ---------------------------------------------------------------------------------------------


def _elsewhere(tmp_path: Path, root: Path) -> Path:
    """A valid scene outside the dataset root (a copy of scene_a)."""
    import shutil

    out = tmp_path / "elsewhere" / "scene"
    shutil.copytree(root / "training/scene_a", out)
    return out


def test_split_entries_outside_the_data_root_are_errors_naming_file_and_line(tmp_path):
    root = make_folder(tmp_path / "f")
    other = _elsewhere(tmp_path, root)
    rel = os.path.relpath(other, root / "training")
    assert rel.startswith("..") and (root / "training" / rel).is_dir()  # readable if allowed
    split = write_lines(tmp_path / "train_files.txt", ["scene_a 1 l", f"{rel} 2 l", f"{other} 3 l"])
    with pytest.raises(DatasetError, match="2 entries of split file") as ei:
        FolderDataset(str(root), "train", FH, FW, split_file=str(split))
    msg = str(ei.value)
    assert f"split file {split}, line 2: '{rel}' resolves to {os.path.normpath(other)}, outside" in msg
    assert f"split file {split}, line 3: '{other}' is an absolute path" in msg
    lst = write_lines(root / "train.txt", ["scene_a", "../../elsewhere/scene"])
    with pytest.raises(DatasetError, match=f"scene list {lst}, line 2: '../../elsewhere/scene' resolves to"):
        FolderDataset(str(root), "train", FH, FW)
    test_split = write_lines(tmp_path / "test_files.txt", ["color 0 l", "../training/scene_a 1 l"])
    with pytest.raises(DatasetError, match=f"split file {test_split}, line 2: '../training/scene_a' resolves"):
        FolderTestDataset(str(root), FH, FW, split_file=str(test_split))
    # the check reports each line as an error and still checks the rest
    problems = [p for p in check_data(folder_dm(root, train_split=str(split)), stages=("fit",)) if p.severity == "error"]
    assert sorted(p.problem.split(": ")[0] for p in problems) == [f"split file {split}, line 2",
                                                                   f"split file {split}, line 3"]


def test_scene_folders_that_are_symlinks_elsewhere_still_work(tmp_path):
    root = make_folder(tmp_path / "f")
    other = _elsewhere(tmp_path, root)
    (root / "training/linked").symlink_to(other, target_is_directory=True)
    split = write_lines(tmp_path / "train_files.txt", ["linked 1 l", "./scene_b/ 2 l"])
    assert len(FolderDataset(str(root), "train", FH, FW, split_file=str(split))) == 2
    write_lines(root / "train.txt", ["linked", "scene_b"])
    assert len(FolderDataset(str(root), "train", FH, FW)) == 4 + 2
    link_root = tmp_path / "root_link"  # a data_root that is itself a symbolic link
    link_root.symlink_to(root, target_is_directory=True)
    assert len(FolderDataset(str(link_root), "train", FH, FW, split_file=str(split))) == 2


# ---------------------------------------------------------------------------------------------
# frames missing from a scene (scene-list mode), frame names that do not sort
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
