"""dcpi.data.kitti: KITTI raw calibration, velodyne GT and its export, training and test samples, and the rules for
its split files and root, on a tiny KITTI tree in the real layout (``tests.datatrees.make_kitti``)."""
from __future__ import annotations

import logging
import warnings

import cv2
import numpy as np
import pytest
import torch

from dcpi.data import DatasetError, KittiCalib, KittiRawDataset, KittiTestDataset, export_gt_depths, generate_depth_map
from dcpi.data.io import DataWarning, read_velodyne
from dcpi.geometry import flip_intrinsics, scale_intrinsics
from tests.datatrees import (
    CX2,
    CX3,
    CY2,
    CY3,
    DATE,
    F2,
    F3,
    FOLDER,
    KH,
    KW,
    TEST_KEYS,
    TRAIN_KEYS,
    VELO_EXPECTED,
    VELO_POINTS,
    aa_resize,
    make_kitti,
    write_lines,
)

# ---------------------------------------------------------------------------------------------
# calibration, velodyne GT, export
# ---------------------------------------------------------------------------------------------


def test_kitti_calibration_parsing(kitti_root):
    cal = KittiCalib(kitti_root / DATE)
    assert cal.cam2cam["calib_time"] == "09-Jan-2012 13:57:47"
    np.testing.assert_allclose(cal.K(2), [[F2, 0, CX2], [0, F2, CY2], [0, 0, 1]])
    np.testing.assert_allclose(cal.K(3), [[F3, 0, CX3], [0, F3, CY3], [0, 0, 1]])
    assert cal.image_shape(2) == (KH, KW)


def test_velodyne_projection_is_the_eigen_protocol(kitti_root):
    velo = kitti_root / FOLDER / "velodyne_points/data/0000000002.bin"
    gt = generate_depth_map(kitti_root / DATE, velo, cam=2)
    assert gt.shape == (KH, KW) and gt.dtype == np.float32
    expected = np.zeros((KH, KW), np.float32)
    for (r, c), d in VELO_EXPECTED.items():
        expected[r, c] = d
    np.testing.assert_array_equal(gt, expected)
    # projective depth instead of the velodyne x coordinate: camera z = x + 1
    gz = generate_depth_map(kitti_root / DATE, velo, cam=2, vel_depth=False)
    assert gz[19, 59] == pytest.approx(10.0) and gz[39, 59] == pytest.approx(8.0)


def test_export_gt_depths_eigen_and_benchmark(kitti_root, tmp_path):
    split = write_lines(tmp_path / "eigen" / "test_files.txt", [f"{FOLDER} 0000000002 l", f"{FOLDER} 2 l"])
    out = export_gt_depths(kitti_root, split, tmp_path / "gt.npz", split="eigen")
    from dcpi.gt_file import read_gt_file

    with np.load(out, allow_pickle=False) as z:  # pickle-free: one size here, so an (N,H,W) 'data'
        assert str(z["layout"]) == "stacked" and z["data"].shape == (2, KH, KW)
    data = read_gt_file(out)
    assert len(data) == 2 and data[0].dtype == np.float32
    velo = kitti_root / FOLDER / "velodyne_points/data/0000000002.bin"
    np.testing.assert_array_equal(data[0], generate_depth_map(kitti_root / DATE, velo))
    from dcpi.data.kitti import main

    assert main(["export-gt", "--data-root", str(kitti_root), "--split-file", str(split),
                 "--out", str(tmp_path / "b.npz"), "--split", "eigen_benchmark"]) == 0
    b = read_gt_file(tmp_path / "b.npz")
    assert b[1][10, 20] == 12.25 and np.count_nonzero(b[1]) == 1
    # the exported file drives the test set (gt='npz')
    ds = KittiTestDataset(str(kitti_root), str(split), 20, 60, gt_depths_path=str(out))
    assert ds.gt_source == "npz"
    np.testing.assert_array_equal(ds[0]["depth_gt"][0].numpy(), data[0])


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


# ---------------------------------------------------------------------------------------------
# samples, K, flip, augmentation
# ---------------------------------------------------------------------------------------------


def test_kitti_train_sample_contract_and_intrinsics(kitti_root, tmp_path):
    split = write_lines(tmp_path / "s" / "train_files.txt", [f"{FOLDER} 2 l", f"{FOLDER} 0000000002 r"])
    ds = KittiRawDataset(str(kitti_root), str(split), "train", 32, 96, augment=False)
    s = ds[0]
    assert TRAIN_KEYS <= set(s)
    assert s["frames"].shape == (3, 3, 32, 96) and s["frames"].dtype == torch.float32
    assert 0 <= s["frames"].min() and s["frames"].max() <= 1
    assert s["frame_ids"].tolist() == [0, -1, 1] and not bool(s["flipped"]) and s["index"] == 0
    assert torch.equal(s["frames_aug"], s["frames"])
    K2 = torch.tensor([[F2, 0, CX2], [0, F2, CY2], [0, 0, 1]])
    torch.testing.assert_close(s["K"], scale_intrinsics(K2, 96 / KW, 32 / KH))
    assert s["K"][0, 2] == pytest.approx((CX2 + 0.5) * 0.8 - 0.5)  # pixel-centre convention
    assert s["K_scales"].shape == (4, 3, 3) and torch.equal(s["K_scales"][0], s["K"])
    for k in range(1, 4):
        torch.testing.assert_close(s["K_scales"][k], scale_intrinsics(s["K"], (96 // 2**k) / 96, (32 // 2**k) / 32))
    K3 = torch.tensor([[F3, 0, CX3], [0, F3, CY3], [0, 0, 1]])
    torch.testing.assert_close(ds[1]["K"], scale_intrinsics(K3, 96 / KW, 32 / KH))  # side r: P_rect_03
    # the frames are the resized neighbours, in frame_ids order
    ref = cv2.cvtColor(cv2.imread(str(kitti_root / FOLDER / "image_02/data/0000000001.png")), cv2.COLOR_BGR2RGB)
    torch.testing.assert_close(s["frames"][1], aa_resize(ref, 32, 96))
    # stride 2: frames 0, 2, 4 around target 2
    ds2 = KittiRawDataset(str(kitti_root), str(split), "train", 32, 96, frame_ids=[0, -1, 1], stride=2, augment=False)
    assert ds2[0]["frame_ids"].tolist() == [0, -2, 2]


def _blob_centroid(img: torch.Tensor, u: float, v: float, r: int = 6) -> tuple[float, float]:
    g = img.mean(0).numpy().astype(np.float64)
    v0, u0 = int(round(v)), int(round(u))
    win = g[v0 - r: v0 + r + 1, u0 - r: u0 + r + 1]
    w = np.clip(win - np.median(g), 0, None)
    vv, uu = np.mgrid[v0 - r: v0 + r + 1, u0 - r: u0 + r + 1]
    return float((w * uu).sum() / w.sum()), float((w * vv).sum() / w.sum())


def test_resized_K_projects_onto_the_same_scene_point_and_flip_mirrors(tmp_path):
    root = make_kitti(tmp_path / "k", n_frames=3)
    X = np.array([1.37, -0.43, 10.0])  # camera-2 coordinates
    u0, v0 = F2 * X[0] / X[2] + CX2, F2 * X[1] / X[2] + CY2
    vv, uu = np.mgrid[0:KH, 0:KW]
    blob = 60 + 160 * np.exp(-((uu - u0) ** 2 + (vv - v0) ** 2) / (2 * 2.5**2))
    cv2.imwrite(str(root / FOLDER / "image_02/data/0000000001.png"), np.repeat(blob[..., None], 3, 2).round().astype(np.uint8))
    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 1 l"])
    for flip in (False, True):
        ds = KittiRawDataset(str(root), str(split), "train", 20, 60, flip_p=float(flip), jitter_p=0.0)
        s = ds[0]
        assert bool(s["flipped"]) == flip
        K = s["K"].double().numpy()
        Xm = X * np.array([-1.0, 1, 1]) if flip else X  # the flipped image sees the mirrored world
        p = K @ Xm
        u, v = p[0] / p[2], p[1] / p[2]
        cu, cv_ = _blob_centroid(s["frames"][0], u, v)
        assert abs(cu - u) < 0.05 and abs(cv_ - v) < 0.05, (flip, cu, cv_, u, v)
        if flip:
            plain = KittiRawDataset(str(root), str(split), "train", 20, 60, augment=False)[0]
            torch.testing.assert_close(s["K"], flip_intrinsics(plain["K"], 60))
            assert s["K"][0, 2] == pytest.approx(59 - plain["K"][0, 2].item())
            assert torch.equal(s["frames"], plain["frames"].flip(-1))
            torch.testing.assert_close(s["K_scales"][2], scale_intrinsics(s["K"], 15 / 60, 5 / 20))


def test_augmentation_is_deterministic_under_seed(kitti_root, tmp_path):
    split = write_lines(tmp_path / "t.txt", [f"{FOLDER} 2 l", f"{FOLDER} 1 r", f"{FOLDER} 3 l"])
    ds = KittiRawDataset(str(kitti_root), str(split), "train", 16, 48)
    runs = []
    for _ in range(2):
        torch.manual_seed(123)
        runs.append([ds[i]["frames_aug"] for i in range(3)] + [ds[i]["flipped"] for i in range(3)])
    assert all(torch.equal(a, b) for a, b in zip(*runs, strict=True))


def test_kitti_test_samples_velodyne_and_benchmark(kitti_root, tmp_path):
    eig = write_lines(tmp_path / "eigen" / "test_files.txt", [f"{FOLDER} 0000000002 l"])
    s = KittiTestDataset(str(kitti_root), str(eig), 32, 96)[0]
    assert TEST_KEYS <= set(s) and s["image"].shape == (3, 32, 96) and s["depth_gt"].shape == (1, KH, KW)
    assert s["depth_gt"][0, 19, 59] == 9.0
    ben = write_lines(tmp_path / "eigen_benchmark" / "test_files.txt", [f"{FOLDER} 2 l"])
    sb = KittiTestDataset(str(kitti_root), str(ben), 32, 96)[0]
    assert sb["depth_gt"][0, 10, 20] == 12.25


def test_missing_neighbour_raises_or_falls_back(kitti_root, tmp_path, caplog):
    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 2 l", f"{FOLDER} 4 l"])
    missing = kitti_root / FOLDER / "image_02/data/0000000005.png"
    with pytest.raises(DatasetError, match="missing neighbour") as ei:
        KittiRawDataset(str(kitti_root), str(split), "train", 16, 48)
    assert str(missing) in str(ei.value) and "allow_missing_neighbors" in str(ei.value)
    with caplog.at_level(logging.WARNING):
        ds = KittiRawDataset(str(kitti_root), str(split), "train", 16, 48, augment=False, allow_missing_neighbors=True)
    assert "centre frame" in caplog.text
    s = ds[1]
    assert torch.equal(s["frames"][2], s["frames"][0]) and not torch.equal(s["frames"][1], s["frames"][0])


# ---------------------------------------------------------------------------------------------
# split files and root (the folder format's rules, tests/test_data_folder.py)
# ---------------------------------------------------------------------------------------------


def test_kitti_duplicate_split_lines_are_dropped_with_a_warning(kitti_root, tmp_path):
    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 2 l", f"{FOLDER} 3 l", f"{FOLDER} 0000000002 l"])
    with pytest.warns(DataWarning, match=r"(?s)train_files\.txt.*line 3 .* repeats line 1"):
        ds = KittiRawDataset(str(kitti_root), str(split), "train", 16, 48, augment=False)
    assert len(ds) == 2
    other_side = write_lines(tmp_path / "sides.txt", [f"{FOLDER} 2 l", f"{FOLDER} 2 r"])  # two cameras: kept
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        assert len(KittiRawDataset(str(kitti_root), str(other_side), "train", 16, 48, augment=False)) == 2


@pytest.mark.parametrize("entry", ["../elsewhere/2011_09_26_drive_0001_sync", "/abs/2011_09_26_drive_0001_sync"])
def test_kitti_split_entries_outside_the_root_are_errors_naming_the_line(kitti_root, tmp_path, entry):
    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 2 l", f"{entry} 2 l"])
    with pytest.raises(DatasetError, match=r"(?s)train_files\.txt: 1 entr.* outside .*line 2: "):
        KittiRawDataset(str(kitti_root), str(split), "train", 16, 48, augment=False)


def test_a_kitti_root_that_is_a_file_says_so(tmp_path):
    f = tmp_path / "kitti_raw"
    f.write_text("not a folder")
    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 2 l"])
    with pytest.raises(DatasetError, match=r"kitti_raw is a file, not a folder"):
        KittiRawDataset(str(f), str(split), "train", 16, 48, augment=False)
