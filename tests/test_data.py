"""Datasets and DataModules (issue 6): tiny fixture trees in each real layout, built here."""
from __future__ import annotations

import logging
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
    KittiCalib,
    KittiDataModule,
    KittiRawDataset,
    KittiTestDataset,
    Make3DDataModule,
    Make3DDataset,
    SyntheticDataModule,
    export_gt_depths,
    generate_depth_map,
    read_split_file,
)
from dcpi.data.transforms import apply_jitter, resize_flow, sample_jitter
from dcpi.geometry import flip_intrinsics, rigid_flow, scale_intrinsics, warp
from tests.conftest import TINY_SYNTHETIC

SPLITS = Path(__file__).resolve().parents[2] / "shared/data/splits"
TRAIN_KEYS = {"frames", "frames_aug", "frame_ids", "K", "K_scales", "flipped", "index"}
TEST_KEYS = {"image", "depth_gt", "K", "index"}

# ---------------------------------------------------------------------------------------------
# Fixture builders
# ---------------------------------------------------------------------------------------------
DATE, DRIVE = "2011_09_26", "2011_09_26_drive_0001_sync"
FOLDER = f"{DATE}/{DRIVE}"
KH, KW = 40, 120  # KITTI-like image size (S_rect_02 = 120 40)
F2, CX2, CY2 = 50.0, 60.0, 20.0  # P_rect_02
F3, CX3, CY3 = 52.0, 58.0, 21.0  # P_rect_03
VELO_T = (0.0, 0.0, 1.0)  # camera z = velodyne x + 1: projective depth != velodyne x


def _fmt(vals) -> str:
    return " ".join(f"{v:.6e}" for v in np.ravel(vals))


def write_kitti_calib(d: Path, p_rect_02=None) -> None:
    eye = np.eye(3)
    P2 = np.array([[F2, 0, CX2, 0], [0, F2, CY2, 0], [0, 0, 1, 0]]) if p_rect_02 is None else p_rect_02
    P3 = np.array([[F3, 0, CX3, -F3 * 0.54], [0, F3, CY3, 0], [0, 0, 1, 0]])
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for c in range(4):
        lines += [
            f"S_0{c}: {_fmt([1392, 512])}", f"K_0{c}: {_fmt(eye * 700)}", f"D_0{c}: {_fmt(np.zeros(5))}",
            f"R_0{c}: {_fmt(eye)}", f"T_0{c}: {_fmt(np.zeros(3))}", f"S_rect_0{c}: {_fmt([KW, KH])}",
            f"R_rect_0{c}: {_fmt(eye)}",
            f"P_rect_0{c}: {_fmt(P2 if c in (0, 2) else P3)}",
        ]
    d.mkdir(parents=True, exist_ok=True)
    (d / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    # velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd)
    R = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    (d / "calib_velo_to_cam.txt").write_text(
        "calib_time: 15-Mar-2012 11:37:16\n"
        f"R: {_fmt(R)}\nT: {_fmt(VELO_T)}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n"
    )


def _velo_point(u, v, x):
    """Velodyne point with forward coordinate x whose projection (cam 2) is (u, v)."""
    zc = x + VELO_T[2]
    return [x, -(u - CX2) * zc / F2, -(v - CY2) * zc / F2, 0.5]


# (points in file order, expected non-zero GT pixels {(row, col): depth})
VELO_POINTS = [
    _velo_point(59.95, 20.0, 19.0),  # same pixel as the next point, farther: the nearest wins
    _velo_point(60.0, 20.0, 9.0),  # -> round - 1 = (19, 59), depth = velodyne x = 9
    [-5.0, 0.0, 0.0, 0.5],  # behind the velodyne (x < 0): dropped (would project onto (19, 59))
    _velo_point(160.0, 20.0, 9.0),  # right of the image: dropped
    _velo_point(1.2, 30.0, 9.0),  # -> (29, 0)
    _velo_point(0.4, 25.0, 9.0),  # round(0.4) - 1 = -1: dropped
    _velo_point(120.4, 20.0, 9.0),  # round - 1 = 119 < W: kept at (19, 119)
    _velo_point(119.6, 19.8, 25.0),  # same pixel, after the nearer point: still the nearest wins
    _velo_point(120.6, 25.0, 9.0),  # round - 1 = 120: dropped
    _velo_point(60.0, 40.4, 7.0),  # -> (39, 59)
]
VELO_EXPECTED = {(19, 59): 9.0, (29, 0): 9.0, (19, 119): 9.0, (39, 59): 7.0}


def _texture(rng, h, w):
    base = rng.integers(0, 256, size=(h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(base, (w, h), interpolation=cv2.INTER_LINEAR)


def make_kitti(root: Path, n_frames: int = 5, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    write_kitti_calib(root / DATE)
    drive = root / DATE / DRIVE
    for cam in (2, 3):
        d = drive / f"image_0{cam}" / "data"
        d.mkdir(parents=True)
        for i in range(n_frames):
            cv2.imwrite(str(d / f"{i:010d}.png"), _texture(rng, KH, KW))
    vd = drive / "velodyne_points" / "data"
    vd.mkdir(parents=True)
    np.asarray(VELO_POINTS, np.float32).tofile(vd / f"{2:010d}.bin")
    gd = drive / "proj_depth" / "groundtruth" / "image_02"
    gd.mkdir(parents=True)
    bench = np.zeros((KH, KW), np.uint16)
    bench[10, 20] = 256 * 12 + 64  # 12.25 m
    cv2.imwrite(str(gd / f"{2:010d}.png"), bench)
    return root


def write_lines(path: Path, lines) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(l + "\n" for l in lines))
    return path


FH, FW = 24, 80  # folder-format stored images
FOLDER_K = np.array([[40.0, 0, 39.5], [0, 40.0, 11.5], [0, 0, 1]])


def make_folder(root: Path, gt_format: str = "npy", seed: int = 0, gt_hw=(FH, FW)) -> Path:
    rng = np.random.default_rng(seed)
    for scene, n in (("scene_a", 6), ("scene_b", 4)):
        d = root / "training" / scene
        (d / "leres_depth").mkdir(parents=True)
        np.savetxt(d / "cam.txt", FOLDER_K)
        for i in range(n):
            cv2.imwrite(str(d / f"{i:06d}.jpg"), _texture(rng, FH, FW))
            cv2.imwrite(str(d / "leres_depth" / f"{i:06d}.png"), rng.integers(1, 60000, (FH, FW)).astype(np.uint16))
    write_lines(root / "train.txt", ["scene_a", "scene_b"])
    write_lines(root / "val.txt", ["scene_b"])
    t = root / "testing"
    (t / "color").mkdir(parents=True)
    (t / "depth").mkdir()
    for i in range(2):
        cv2.imwrite(str(t / "color" / f"{i:06d}.jpg"), _texture(rng, FH, FW))
        gh, gw = gt_hw
        dense = np.zeros((gh, gw), np.float32)
        dense[3, 5], dense[gh - 1, gw - 2] = 4.5 + i, 30.0
        if gt_format == "npy":
            np.save(t / "depth" / f"{i:06d}.npy", dense)
        elif gt_format == "sparse_npz":
            from scipy import sparse

            sparse.save_npz(t / "depth" / f"{i:06d}.npz", sparse.csr_matrix(dense))
        else:
            pts = np.array([[5.2, 3.4, 4.5 + i], [5.0, 2.6, 9.0], [gw - 2, gh - 1, 30.0], [gw + 3, 1, 7.0], [1, 1, -2.0]])
            np.save(t / "depth" / f"{i:06d}.npy", pts)
    return root


def make_make3d(root: Path, names=("n1", "n2"), hw=(64, 48)) -> Path:
    from scipy.io import savemat

    rng = np.random.default_rng(0)
    (root / "Test134").mkdir(parents=True)
    (root / "Gridlaserdata").mkdir()
    for k, n in enumerate(names):
        cv2.imwrite(str(root / "Test134" / f"img-{n}.jpg"), _texture(rng, *hw))
        g = np.zeros((55, 305, 4))
        g[:, :, 3] = 1.0 + k + np.arange(305)[None] / 100.0
        savemat(root / "Gridlaserdata" / f"depth_sph_corr-{n}.mat", {"Position3DGrid": g})
    return root


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    return make_kitti(tmp_path_factory.mktemp("kitti"))


#: the stored resolution of the session's tiny synthetic set (tests/conftest.py)
SH, SW = TINY_SYNTHETIC["height"], TINY_SYNTHETIC["width"]


@pytest.fixture(scope="module")
def synthetic_root(tiny_synthetic):
    return tiny_synthetic  # tests/conftest.py; read only here


# ---------------------------------------------------------------------------------------------
# Split files
# ---------------------------------------------------------------------------------------------
REAL_COUNTS = {
    "eigen/test_files.txt": 697,
    "eigen_benchmark/test_files.txt": 652,
    "eigen_zhou/train_files.txt": 39810,
    "eigen_zhou/val_files.txt": 4424,
    "eigen_zhou_pp/train_files.txt": 42576,
    "eigen_zhou_pp/val_files.txt": 2266,
    "eigen_zhou_pp/test_files.txt": 697,
    "ddad/train_files.txt": 12609,
    "ddad/val_files.txt": 3950,
    "ddad/test_files.txt": 3950,
    "nuscenes/train_files.txt": 79760,
    "nuscenes/val_files.txt": 6019,
    "nuscenes/test_files.txt": 6019,
    "nuscenes/test_mask_files.txt": 6019,
    "nuscenes_dayclear/test_files.txt": 4449,
    "nuscenes_dayclear/test_mask_files.txt": 4449,
    "waymo/val_files.txt": 2216,
    "waymo/test_files.txt": 2216,
    "waymo/test_mask_files.txt": 1881,
    "make3d/test_files.txt": 134,
    "diml/test_files.txt": 500,
}


@pytest.mark.skipif(not SPLITS.is_dir(), reason=f"split files not found at {SPLITS} (../shared/data/splits)")
def test_every_real_split_file_parses_with_expected_counts():
    found = sorted(str(p.relative_to(SPLITS)) for p in SPLITS.glob("*/*.txt"))
    assert set(found) == set(REAL_COUNTS), "new or missing split files: update REAL_COUNTS"
    for rel, n in REAL_COUNTS.items():
        lines = read_split_file(SPLITS / rel)
        assert len(lines) == n, rel
        if rel.startswith("make3d"):
            assert lines[0].frame is None and lines[0].folder == "060705-17.10.14-p-049t000"
        else:
            assert all(isinstance(l.frame, int) and l.frame >= 0 for l in lines), rel
    e = read_split_file(SPLITS / "eigen/test_files.txt")[0]
    b = read_split_file(SPLITS / "eigen_benchmark/test_files.txt")[0]
    assert (e.frame_str, b.frame_str) == ("0000000069", "69") and e.frame == b.frame == 69
    assert e.folder == "2011_09_26/2011_09_26_drive_0002_sync" and e.cam == 2
    z = read_split_file(SPLITS / "eigen_zhou/train_files.txt")
    assert {l.side for l in z} == {"l", "r"} and z[0].cam == 3


def test_split_parser_formats_and_errors(tmp_path):
    p = tmp_path / "crlf.txt"
    p.write_bytes(b"a/b 0000000012 l\r\n\r\na/b 7 r\r\n")
    L = read_split_file(p)
    assert [(l.folder, l.frame, l.side, l.cam) for l in L] == [("a/b", 12, "l", 2), ("a/b", 7, "r", 3)]
    two = write_lines(tmp_path / "two.txt", ["scenes/scene-0003 6"])
    assert read_split_file(two)[0].side is None and read_split_file(two)[0].frame == 6
    for name, lines, what in [
        ("empty.txt", [], "empty split"),
        ("blank.txt", ["", "   "], "empty split"),
        ("side.txt", ["a 1 x"], "side"),
        ("frame.txt", ["a b l"], "not an integer"),
        ("mixed.txt", ["a 1 l", "a 2"], "columns"),
        ("four.txt", ["a 1 l extra"], "columns"),
    ]:
        f = write_lines(tmp_path / name, lines)
        with pytest.raises(DatasetError, match=what) as ei:
            read_split_file(f)
        assert str(f) in str(ei.value)
    with pytest.raises(DatasetError, match="missing split file"):
        read_split_file(tmp_path / "nope.txt")


# ---------------------------------------------------------------------------------------------
# KITTI: calibration, velodyne GT, export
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


# ---------------------------------------------------------------------------------------------
# KITTI samples, K, flip, jitter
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
    torch.testing.assert_close(s["frames"][1], _aa_resize(ref, 32, 96))
    # stride 2: frames 0, 2, 4 around target 2
    ds2 = KittiRawDataset(str(kitti_root), str(split), "train", 32, 96, frame_ids=[0, -1, 1], stride=2, augment=False)
    assert ds2[0]["frame_ids"].tolist() == [0, -2, 2]


def _aa_resize(img: np.ndarray, h: int, w: int) -> torch.Tensor:
    """Reference: antialiased bilinear resize on uint8, then [0,1] float (3,h,w)."""
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None]
    y = torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", antialias=True)
    return y[0].float() / 255


def test_resize_is_antialiased():
    from dcpi.data.transforms import resize_image

    checker = ((np.indices((40, 120)).sum(0) % 2) * 255).astype(np.uint8)
    img = np.repeat(checker[..., None], 3, 2)
    small = resize_image(img, 17, 50)  # non-integer factor: plain bilinear would alias (up to +-96)
    assert small.shape == (17, 50, 3) and small.dtype == np.uint8
    assert np.abs(small.astype(float) - 127.5).max() <= 3
    assert resize_image(img, 40, 120) is img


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


def test_color_jitter_same_parameters_on_every_frame_and_frames_untouched(tmp_path):
    root = tmp_path / "f"
    d = root / "training" / "s"
    d.mkdir(parents=True)
    np.savetxt(d / "cam.txt", FOLDER_K)
    cv2.imwrite(str(d / "000000.png"), _texture(np.random.default_rng(1), FH, FW))
    for i in range(1, 4):  # byte-identical frames
        (d / f"{i:06d}.png").write_bytes((d / "000000.png").read_bytes())
    write_lines(root / "train.txt", ["s"])
    plain = FolderDataset(str(root), "train", FH, FW, augment=False)
    jit = FolderDataset(str(root), "train", FH, FW, flip_p=0.0, jitter_p=1.0)
    torch.manual_seed(0)
    for i in range(len(jit)):
        s, p = jit[i], plain[i]
        assert torch.equal(s["frames"], p["frames"])  # frames stay un-augmented
        assert not torch.allclose(s["frames_aug"], s["frames"])
        assert torch.equal(s["frames_aug"][0], s["frames_aug"][1]) and torch.equal(s["frames_aug"][0], s["frames_aug"][2])


def test_hue_step_matches_torchvision():
    from torchvision.transforms.v2 import functional as TF

    from dcpi.data.transforms import adjust_hue

    x = torch.rand(2, 3, 10, 14, generator=torch.Generator().manual_seed(0))
    x[0, :, :3] = 0.4  # grey pixels: hue undefined, unchanged
    for h in (-0.1, 0.03, 0.1):
        torch.testing.assert_close(adjust_hue(x, h), TF.adjust_hue(x, h), atol=1e-5, rtol=0)


def test_apply_jitter_equals_one_draw_applied_frame_by_frame():
    torch.manual_seed(3)
    frames = torch.rand(3, 3, 8, 12)
    before = frames.clone()
    p = sample_jitter()
    assert 0.8 <= p.brightness <= 1.2 and 0.8 <= p.contrast <= 1.2 and -0.1 <= p.hue <= 0.1
    batched = apply_jitter(frames, p)
    assert not torch.allclose(batched, frames)  # the draw changed the colours
    for f in range(3):
        torch.testing.assert_close(batched[f], apply_jitter(frames[f], p))
    assert torch.equal(frames, before)  # the input is not modified in place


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


# ---------------------------------------------------------------------------------------------
# Folder format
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


def test_folder_gt_extras_flip_consistently(synthetic_root):
    """Flipping keeps GT flow = rigid flow(GT depth, K, GT pose) on static pixels."""
    for flip in (0.0, 1.0):
        ds = FolderDataset(str(synthetic_root), "train", SH, SW, load_gt_extras=True, flip_p=flip, jitter_p=0.0)
        s = ds[0]
        assert {"depth_gt", "flow_gt", "pose_gt", "dynamic_mask"} <= set(s) and bool(s["flipped"]) == bool(flip)
        fr, valid = rigid_flow(s["depth_gt"][None], s["K"][None], s["pose_gt"][None])
        ok = valid[0, 0] & ~s["dynamic_mask"][0]
        err = (fr[0] - s["flow_gt"]).norm(dim=0)[ok]
        assert ok.float().mean() > 0.5 and err.median() < 0.01 and err.max() < 0.51, (flip, err.median(), err.max())
    plain = FolderDataset(str(synthetic_root), "train", SH, SW, load_gt_extras=True, augment=False)[0]
    torch.testing.assert_close(s["flow_gt"][0], -plain["flow_gt"][0].flip(-1))
    assert torch.equal(s["depth_gt"], plain["depth_gt"].flip(-1))


def test_folder_snippet_poses_warp_each_source_onto_the_target(synthetic_root):
    """``poses_gt``: the identity for the target, ``pose_gt`` for +1, and for -1 the inverse of
    frame t-1's pose file: warping each source with the rigid flow of (GT depth, K, its pose)
    reproduces the target on static pixels, flipped or not; frame t-1's own file (not inverted)
    does not."""
    for flip in (0.0, 1.0):
        ds = FolderDataset(str(synthetic_root), "train", SH, SW, load_gt_extras=True, flip_p=flip, jitter_p=0.0)
        for i in (0, len(ds) - 1):
            s = ds[i]
            ids = s["frame_ids"].tolist()
            P = s["poses_gt"]
            assert P.shape == (len(ids), 4, 4) and bool(s["flipped"]) == bool(flip)
            torch.testing.assert_close(P[ids.index(0)], torch.eye(4))
            assert torch.equal(P[ids.index(1)], s["pose_gt"])
            errs = {}
            for name, T in (("-1", P[ids.index(-1)]), ("+1", P[ids.index(1)]),
                            ("-1 not inverted", torch.linalg.inv(P[ids.index(-1)]))):
                src = s["frames"][ids.index(-1) if name.startswith("-1") else ids.index(1)]
                fr, valid = rigid_flow(s["depth_gt"][None], s["K"][None], T[None])
                warped, inb = warp(src[None], fr)
                ok = valid[0, 0] & inb[0, 0] & ~s["dynamic_mask"][0]
                assert ok.float().mean() > 0.5
                # the median: occlusion edges and resampling of the sharp texture set a floor on the mean
                errs[name] = float((warped[0] - s["frames"][ids.index(0)]).abs().mean(0)[ok].median())
            assert errs["-1"] < 0.01 and errs["+1"] < 0.01, (flip, i, errs)
            assert errs["-1 not inverted"] > 2 * errs["-1"], (flip, i, errs)


def test_folder_snippet_poses_need_frame_t_minus_1s_file(tmp_path, synthetic_root):
    """A missing pose file of a source frame t-1 is named at index time, not at load time."""
    import shutil

    root = tmp_path / "syn"
    shutil.copytree(synthetic_root, root)
    scene = sorted(p for p in (root / "training").iterdir() if p.is_dir() and (p / "pose").is_dir())[0]
    first = sorted((scene / "pose").iterdir())[0]  # frame 0: a source at -1, never a target
    first.unlink()
    with pytest.raises(DatasetError, match="missing GT") as ei:
        FolderDataset(str(root), "train", SH, SW, load_gt_extras=True)
    assert str(first) in str(ei.value)
    full = FolderDataset(str(synthetic_root), "train", SH, SW, load_gt_extras=True)
    # the data check's lenient index leaves out exactly the sample that needs it (target frame 1)
    from dcpi.data.base import lenient_index

    with lenient_index() as problems:
        ds = FolderDataset(str(root), "train", SH, SW, load_gt_extras=True)
    assert [p for p, _ in problems] == [str(first)]
    targets = lambda d: [(sd.name, names[0]) for sd, names, _ in d.samples]  # noqa: E731
    assert targets(ds) == [t for t in targets(full) if t != (scene.name, "000001" + Path(t[1]).suffix)]
    assert len(ds) == len(full) - 1


def test_resize_flow_scales_vectors():
    f = np.stack([np.full((4, 6), 2.0), np.full((4, 6), -1.0)]).astype(np.float32)
    g = resize_flow(f, 8, 3)
    assert g.shape == (2, 8, 3) and np.allclose(g[0], 1.0) and np.allclose(g[1], -2.0)


# ---------------------------------------------------------------------------------------------
# Bad input: each raises a DatasetError naming the file
# ---------------------------------------------------------------------------------------------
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
    bad = text.replace(f"P_rect_02: {_fmt([[F2, 0, CX2, 0], [0, F2, CY2, 0], [0, 0, 1, 0]])}", "P_rect_02: 5.0e+01 0.0 6.0e+01")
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
# Make3D
# ---------------------------------------------------------------------------------------------
def test_make3d_crop_and_gt(tmp_path):
    root = make_make3d(tmp_path / "m")
    split = write_lines(tmp_path / "test_files.txt", ["n2", "n1"])
    ds = Make3DDataset(str(root), str(split), 12, 24)
    s = ds[0]
    assert TEST_KEYS <= set(s) and s["image"].shape == (3, 12, 24) and s["depth_gt"].shape == (1, 55, 305)
    assert s["depth_gt"][0, 0, 0] == pytest.approx(2.0)  # n2 listed first
    img = cv2.cvtColor(cv2.imread(str(root / "Test134/img-n2.jpg")), cv2.COLOR_BGR2RGB)
    crop = img[20:44]  # 2:1 centre crop of a 48x64 (WxH) image, as rows 710:1562 of 1704x2272
    torch.testing.assert_close(s["image"], _aa_resize(crop, 12, 24))
    with pytest.raises(DatasetError) as ei:
        Make3DDataset(str(root), str(write_lines(tmp_path / "bad.txt", ["n3"])))
    assert str(root / "Test134/img-n3.jpg") in str(ei.value)


# ---------------------------------------------------------------------------------------------
# DataModules
# ---------------------------------------------------------------------------------------------
def _check_train_batch(b, B, F, H, W, S=4):
    assert TRAIN_KEYS <= set(b)
    assert b["frames"].shape == (B, F, 3, H, W) and b["frames_aug"].shape == (B, F, 3, H, W)
    assert b["K"].shape == (B, 3, 3) and b["K_scales"].shape == (B, S, 3, 3) and b["frame_ids"].shape == (B, F)
    assert b["flipped"].dtype == torch.bool and b["index"].dtype == torch.int64


def _check_test_batch(b, H, W, gt_hw):
    assert TEST_KEYS <= set(b)
    assert b["image"].shape == (1, 3, H, W) and b["depth_gt"].shape == (1, 1, *gt_hw) and b["K"].shape == (1, 3, 3)


def test_kitti_datamodule_batches(kitti_root, tmp_path):
    sd = tmp_path / "eigen_zhou"
    write_lines(sd / "train_files.txt", [f"{FOLDER} {i} {s}" for i in (1, 2, 3) for s in "lr"])
    write_lines(sd / "val_files.txt", [f"{FOLDER} 2 l"])
    td = tmp_path / "eigen"
    write_lines(td / "test_files.txt", [f"{FOLDER} 2 l"])
    dm = KittiDataModule(str(kitti_root), str(sd), height=32, width=96, batch_size=4, num_workers=0,
                         test_split_dir=str(td), seed=0)
    dm.setup("fit")
    dm.setup("test")
    _check_train_batch(next(iter(dm.train_dataloader())), 4, 3, 32, 96)
    _check_train_batch(next(iter(dm.val_dataloader())), 1, 3, 32, 96)
    _check_test_batch(next(iter(dm.test_dataloader())), 32, 96, (KH, KW))
    assert len(dm.predict_dataloader()) == 1


def test_kitti_datamodule_reads_the_release_pseudo_depth(tmp_path, capsys):
    """Issue #14: ``pseudo_depth: leres_depth`` reads ``image_0X/data/leres_depth/<frame>.png``
    (the release's LeReS output next to the images), flipped with the frames; configs/kitti.yaml
    turns it and the normal loss (0.01) on."""
    import shutil

    import yaml

    root = make_kitti(tmp_path / "kitti")
    rng = np.random.default_rng(3)
    pd = {}
    for cam in (2, 3):
        d = root / DATE / DRIVE / f"image_0{cam}" / "data" / "leres_depth"
        d.mkdir()
        for i in range(5):
            pd[cam, i] = rng.integers(1, 60000, (KH, KW)).astype(np.uint16)
            cv2.imwrite(str(d / f"{i:010d}.png"), pd[cam, i])
    sd = tmp_path / "eigen_zhou"
    write_lines(sd / "train_files.txt", [f"{FOLDER} {i} {s}" for i in (1, 2, 3) for s in "lr"])
    write_lines(sd / "val_files.txt", [f"{FOLDER} 2 r"])
    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs/data/kitti.yaml").read_text())["init_args"]
    assert cfg["pseudo_depth"] == "leres_depth"
    dm = KittiDataModule(str(root), str(sd), height=KH, width=KW, batch_size=2, num_workers=0, seed=0,
                         pseudo_depth=cfg["pseudo_depth"], flip_p=0.0)
    dm.setup("fit")
    val = dm.val_set[0]  # frame 2 of camera 3, at the stored size: the file as it is
    assert val["pseudo_depth"].shape == (1, KH, KW) and val["pseudo_depth"].dtype == torch.float32
    assert torch.equal(val["pseudo_depth"][0], torch.from_numpy(pd[3, 2].astype(np.float32)))
    b = next(iter(dm.train_dataloader()))
    assert b["pseudo_depth"].shape == (2, 1, KH, KW) and (b["pseudo_depth"] > 0).all()
    # flipped samples flip their pseudo depth with the frames
    flipped = KittiDataModule(str(root), str(sd), height=KH, width=KW, num_workers=0, pseudo_depth="leres_depth",
                              flip_p=1.0, jitter_p=0.0)
    flipped.setup("fit")
    i = next(k for k in range(len(flipped.train_set)) if flipped.train_set[k]["flipped"])
    assert torch.equal(flipped.train_set[i]["pseudo_depth"], dm.train_set[i]["pseudo_depth"].flip(-1))
    # a missing file is an error naming it
    shutil.rmtree(root / DATE / DRIVE / "image_02" / "data" / "leres_depth")
    with pytest.raises(DatasetError, match="leres_depth"):
        dm.train_set[0]
    # the config: the release's KITTI script (normal loss 0.01 on the leres_depth pseudo depth)
    with pytest.raises(SystemExit):
        from dcpi import cli

        cli.main(["fit", "--config", str(Path(__file__).resolve().parents[1] / "configs/kitti.yaml"), "--print_config"])
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["model"]["init_args"]["loss"]["normal_weight"] == 0.01
    assert printed["data"]["init_args"]["pseudo_depth"] == "leres_depth"


def _preset(name: str, **kw) -> FolderDataModule:
    """``configs/data/<name>.yaml`` (a preset of FolderDataModule) with ``kw`` on top."""
    import yaml

    doc = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "data" / f"{name}.yaml").read_text())
    assert doc["class_path"] == "dcpi.data.FolderDataModule"
    return FolderDataModule(**{**doc["init_args"], **kw})


@pytest.mark.parametrize("name,fmt,gt_hw", [("ddad", "sparse_npz", (FH, FW)), ("nuscenes", "points", (900, 1600)),
                                           ("waymo", "points", (1280, 1920)), ("diml", "npy", (FH, FW))])
def test_folder_presets_batches(tmp_path, name, fmt, gt_hw):
    root = make_folder(tmp_path / "f", fmt, gt_hw=gt_hw)
    dm = _preset(name, data_root=str(root), height=16, width=48, batch_size=2, num_workers=0, pseudo_depth=None)
    assert dm.ds_kwargs["gt_format"] == fmt and dm.eval_protocol == name
    if fmt == "points":
        assert dm.ds_kwargs["gt_size"] == gt_hw
    dm.setup("fit")
    dm.setup("test")
    _check_train_batch(next(iter(dm.train_dataloader())), 2, 3, 16, 48)
    _check_train_batch(next(iter(dm.val_dataloader())), 2, 3, 16, 48)
    with pytest.warns(UserWarning, match="nominal K"):
        _check_test_batch(next(iter(dm.test_dataloader())), 16, 48, gt_hw)


def test_synthetic_datamodule_batches(synthetic_root, tmp_path, caplog):
    dm = SyntheticDataModule(str(synthetic_root), batch_size=2, num_workers=0)
    dm.setup("fit")
    dm.setup("test")
    b = next(iter(dm.train_dataloader()))
    _check_train_batch(b, 2, 3, SH, SW)
    assert b["depth_gt"].shape == (2, 1, SH, SW) and b["flow_gt"].shape == (2, 2, SH, SW) and b["pose_gt"].shape == (2, 4, 4)
    assert b["dynamic_mask"].dtype == torch.bool
    _check_train_batch(next(iter(dm.val_dataloader())), 2, 3, SH, SW)
    t = next(iter(dm.test_dataloader()))
    _check_test_batch(t, SH, SW, (SH, SW))
    assert t["eval_mask"].dtype == torch.bool and t["dynamic_mask"].shape == (1, 1, SH, SW)
    sky = cv2.imread(str(synthetic_root / "testing/sky/000000.png"), cv2.IMREAD_UNCHANGED) > 0
    assert torch.equal(t["eval_mask"][0, 0], torch.from_numpy(~sky))
    # prepare_data generates a missing set when asked to (here: a tiny one), and says so
    out = tmp_path / "gen"
    kw = dict(scenes=1, val_scenes=0, test_scenes=0, frames=3, height=16, width=48, num_workers=0)
    with pytest.raises(DatasetError, match="generate: true") as ei:  # a mistyped data_root generates nothing
        SyntheticDataModule(str(out), **kw).prepare_data()
    assert str(out) in str(ei.value) and not out.exists()
    dm2 = SyntheticDataModule(str(out), generate=True, **kw)
    with caplog.at_level(logging.WARNING, logger="dcpi.data.datamodules"):
        dm2.prepare_data()
    assert [r.getMessage() for r in caplog.records if "generating the synthetic set" in r.getMessage()] == [
        f"generating the synthetic set in {out} (scenes=1, val_scenes=0, test_scenes=0, frames=3, height=16, width=48)"]
    assert (out / "train.txt").is_file() and (out / "training/train_000/cam.txt").is_file()
    with pytest.warns(UserWarning, match="validation is switched off"):
        dm2.setup("fit")
    assert dm2.val_dataloader() == [] and len(dm2.train_set) == 1
    assert dm2.has_val_set is False and dm2.val_has_depth_gt is False


def test_synthetic_datamodule_generates_the_asked_contrast_and_refuses_a_set_made_otherwise(tmp_path):
    """texture_contrast reaches the generator; an existing set whose meta.json disagrees with a
    generation parameter that the config gives is an error naming that file and field, and the
    set is left as it was."""
    import json

    out = tmp_path / "tc"
    kw = dict(scenes=1, val_scenes=0, test_scenes=0, frames=3, height=16, width=48, num_workers=0)
    SyntheticDataModule(str(out), generate=True, texture_contrast=3.0, **kw).prepare_data()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["texture_contrast"] == 3.0 and meta["frames"] == 3
    # the contrast reached the renderer: the same scene at the default contrast has other pixels
    # (what the contrast does to the textures is tested in tests/test_synthetic.py)
    ref = tmp_path / "ref"
    SyntheticDataModule(str(ref), generate=True, **kw).prepare_data()
    a = cv2.imread(str(out / "training/train_000/000000.jpg")).astype(np.float32)
    b = cv2.imread(str(ref / "training/train_000/000000.jpg")).astype(np.float32)
    assert np.abs(a - b).mean() > 1.0
    SyntheticDataModule(str(out), texture_contrast=3.0, **kw).prepare_data()  # matches: no error
    SyntheticDataModule(str(out), num_workers=0).prepare_data()  # nothing asked: nothing checked
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    for bad, field in ((dict(texture_contrast=1.0), "texture_contrast=1.0"), (dict(frames=4), "frames=4"),
                       (dict(gen_seed=5), "gen_seed=5"), (dict(scenes=2), "scenes=2")):
        args = {**kw, **bad}
        with pytest.raises(DatasetError, match=field) as ei:
            SyntheticDataModule(str(out), generate=True, **args).prepare_data()
        assert str(out / "meta.json") in str(ei.value) and ei.value.path == str(out / "meta.json")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing regenerated or removed
    with pytest.raises(ValueError, match="texture_contrast must be > 0"):
        SyntheticDataModule(str(out), texture_contrast=0.0)


def test_make3d_datamodule_batches(tmp_path):
    dm = Make3DDataModule(str(make_make3d(tmp_path / "m")), height=16, width=32, num_workers=0)
    dm.setup("test")
    _check_test_batch(next(iter(dm.test_dataloader())), 16, 32, (55, 305))
    with pytest.raises(RuntimeError, match="no training data"):
        dm.train_dataloader()


def test_datamodule_signatures_are_lightningcli_readable():
    jsonargparse = pytest.importorskip("jsonargparse")
    p = jsonargparse.ArgumentParser()
    p.add_class_arguments(FolderDataModule, "data")
    cfg = p.parse_args(["--data.data_root=/x", "--data.frame_ids=[0,-2,2]", "--data.gt_format=points",
                        "--data.gt_size=[900,1600]", "--data.eval_protocol=nuscenes"])
    assert cfg.data.gt_size == (900, 1600) and cfg.data.height == 192 and cfg.data.frame_ids == [0, -2, 2]
    with pytest.raises(SystemExit):  # the GT formats are a Literal: a typo is a parse error
        p.parse_args(["--data.data_root=/x", "--data.gt_format=npz"])
    assert cfg.data.batch_size == 12 and cfg.data.allow_missing_neighbors is False
    p = jsonargparse.ArgumentParser()
    p.add_class_arguments(KittiDataModule, "data")
    cfg = p.parse_args(["--data.data_root=/x", "--data.split_dir=/y"])
    assert (cfg.data.height, cfg.data.width, cfg.data.frame_ids) == (192, 640, [0, -1, 1])
    for cls in (FolderDataModule, SyntheticDataModule, Make3DDataModule):
        q = jsonargparse.ArgumentParser()
        q.add_class_arguments(cls, "data")


# ---------------------------------------------------------------------------------------------
# The resumable training loader (order and augmentation keyed by (seed, epoch, index))
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def resumable_root(tmp_path_factory):
    # not the session's tiny set (3 training snippets): the order tests need >= 8 training
    # samples (2 scenes of 6 frames) for permutations that differ by seed and epoch
    from dcpi.data import synthetic

    out = tmp_path_factory.mktemp("resumable") / "set"
    synthetic.generate(out, scenes=2, val_scenes=0, test_scenes=0, frames=6, height=16, width=48, progress=False)
    return out


def _train_loader(root, seed=3, batch_size=2, num_workers=0):
    dm = SyntheticDataModule(str(root), batch_size=batch_size, num_workers=num_workers, seed=seed)
    dm.setup("fit")
    return dm.train_dataloader()


def _epoch(loader, epoch, n=None):
    loader.sampler.set_epoch(epoch)  # as Lightning does at every epoch start
    out = []
    for b in loader:
        out.append(b)
        if n is not None and len(out) == n:
            break
    return out


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x["index"], y["index"])
        assert torch.equal(x["frames_aug"], y["frames_aug"]) and torch.equal(x["frames"], y["frames"])
        assert torch.equal(x["flipped"], y["flipped"])
        assert torch.equal(x["K"], y["K"])


def test_train_loader_is_keyed_by_seed_and_epoch(resumable_root):
    a, b, c = _train_loader(resumable_root, 3), _train_loader(resumable_root, 3), _train_loader(resumable_root, 4)
    n = len(a.dataset)
    assert n >= 8 and len(a) == n // 2
    e0, e1 = _epoch(a, 0), _epoch(a, 1)
    _same(_epoch(b, 1), e1)  # another loader, same (seed, epoch): the same batches
    _same(_epoch(b, 0), e0)  # and in any epoch order
    order = lambda bs: torch.cat([x["index"] for x in bs]).tolist()  # noqa: E731
    assert sorted(order(e0)) == sorted(order(e1)) == list(range(n))  # each epoch is a permutation
    assert order(e0) != order(e1) and order(_epoch(c, 0)) != order(e0)
    # the augmentation of one sample is drawn per (seed, epoch, index): the flips and jitter
    # differ across epochs (with flip_p = jitter_p = 0.5, 8 samples cannot all draw the same)
    aug = lambda bs: {int(i): x for b in bs for i, x in zip(b["index"], b["frames_aug"], strict=True)}  # noqa: E731
    a0, a1 = aug(e0), aug(e1)
    assert any(not torch.equal(a0[i], a1[i]) for i in a0)
    # and the global RNG is untouched by the loader
    torch.manual_seed(123)
    want = torch.rand(3)
    torch.manual_seed(123)
    _epoch(a, 2)
    assert torch.equal(torch.rand(3), want)


def test_train_loader_resumes_mid_epoch_exactly(resumable_root):
    ref = _train_loader(resumable_root)
    want = _epoch(ref, 0) + _epoch(ref, 1)
    run = _train_loader(resumable_root)
    got = _epoch(run, 0) + _epoch(run, 1, n=2)
    state = run.state_dict()
    assert state["epoch"] == 1 and state["batches"] == 2 and state["seed"] == 3
    # a new process: another seed on its command line, the checkpoint's seed wins
    resumed = _train_loader(resumable_root, seed=99)
    resumed.load_state_dict(state)
    rest = _epoch(resumed, 1)
    assert len(rest) == len(want) - len(got)
    _same(got + rest, want)
    assert resumed.state_dict()["batches"] == len(ref)  # counts the skipped batches too
    _same(_epoch(resumed, 2), _epoch(ref, 2))  # the skip was once only


def test_train_loader_state_at_epoch_end_skips_nothing_in_the_next_epoch(resumable_root):
    ref = _train_loader(resumable_root)
    _epoch(ref, 0)
    state = ref.state_dict()
    assert state == {**state, "epoch": 0, "batches": len(ref)}
    resumed = _train_loader(resumable_root)
    resumed.load_state_dict(state)
    _same(_epoch(resumed, 1), _epoch(ref, 1))
    # an untouched loader's state (a checkpoint before the first step) is a no-op
    fresh = _train_loader(resumable_root)
    resumed = _train_loader(resumable_root)
    resumed.load_state_dict(fresh.state_dict())
    _same(_epoch(resumed, 0), _epoch(fresh, 0))


def test_train_loader_resume_errors(resumable_root):
    run = _train_loader(resumable_root)
    _epoch(run, 0, n=1)
    state = run.state_dict()
    other = _train_loader(resumable_root, batch_size=4)
    other.load_state_dict(state)
    with pytest.raises(ValueError, match="batch size 4 x 1 .* written with batch size 2 x 1"):
        _epoch(other, 0)
    # in another epoch the mid-epoch position does not matter: no error
    other = _train_loader(resumable_root, batch_size=4)
    other.load_state_dict(state)
    assert len(_epoch(other, 1)) == len(other)
    with pytest.raises(KeyError, match="no 'batches'"):
        run.load_state_dict({"seed": 0, "epoch": 0})


@pytest.mark.slow
def test_train_loader_workers_draw_what_the_main_process_draws(resumable_root):
    main = _epoch(_train_loader(resumable_root, num_workers=0), 1)
    _same(_epoch(_train_loader(resumable_root, num_workers=2), 1), main)


def test_train_loader_seed_sources_and_order_mixing(resumable_root, monkeypatch):
    monkeypatch.setenv("PL_GLOBAL_SEED", "11")
    assert _train_loader(resumable_root, seed=None).sampler.seed == 11  # seed_everything's
    assert _train_loader(resumable_root, seed=5).sampler.seed == 5  # the DataModule's own wins
    monkeypatch.delenv("PL_GLOBAL_SEED")
    assert _train_loader(resumable_root, seed=None).sampler.seed == 0
    # torch's DistributedSampler seeds its shuffle with seed + epoch, so (s, e + 1) == (s + 1, e);
    # ours mixes them
    assert _keys(resumable_root, 3, 1) != _keys(resumable_root, 4, 0)
    # two replicas split one epoch: disjoint halves that together cover it (padded by repetition)
    ds = _train_loader(resumable_root).dataset.ds
    from dcpi.data.sampling import EpochSampler

    r0, r1 = EpochSampler(ds, 3, num_replicas=2, rank=0), EpochSampler(ds, 3, num_replicas=2, rank=1)
    k0, k1 = [i for _, i in r0], [i for _, i in r1]
    assert len(k0) == len(k1) == (len(ds) + 1) // 2
    assert set(k0) | set(k1) == set(range(len(ds)))
    if len(ds) % 2 == 0:
        assert not set(k0) & set(k1)


def _keys(root, seed, epoch):
    s = _train_loader(root, seed=seed).sampler
    s.set_epoch(epoch)
    return [i for _, i in s]


def test_datamodule_keeps_the_checkpoint_seed_across_loader_rebuilds(resumable_root):
    dm = SyntheticDataModule(str(resumable_root), batch_size=2, num_workers=0, seed=3)
    dm.setup("fit")
    dm.train_dataloader()
    assert dm.state_dict() == {"train_seed": 3}
    other = SyntheticDataModule(str(resumable_root), batch_size=2, num_workers=0, seed=8)
    other.load_state_dict(dm.state_dict())  # what Lightning does on resume
    other.setup("fit")
    assert other.train_dataloader().sampler.seed == 3 and other.train_dataloader().sampler.seed == 3


def test_train_loader_rebuilt_by_lightning_with_its_own_sampler(resumable_root):
    """overfit_batches: Lightning rebuilds the loader with a SequentialSampler."""
    from lightning.pytorch.utilities.data import _update_dataloader
    from torch.utils.data import SequentialSampler

    dl = _train_loader(resumable_root)
    seq = _update_dataloader(dl, sampler=SequentialSampler(dl.dataset))
    idx = torch.cat([b["index"] for b in seq]).tolist()
    assert idx == list(range(len(dl) * 2))
    assert seq.state_dict()["batches"] == 0
    seq.load_state_dict(dl.state_dict())  # no position to restore: a no-op


def test_keyed_augment_leaves_the_cuda_generators_alone(resumable_root, monkeypatch):
    called = []
    monkeypatch.setattr(torch.cuda, "manual_seed_all", lambda *a: called.append(a))
    monkeypatch.setattr(torch.cuda, "manual_seed", lambda *a: called.append(a))
    _epoch(_train_loader(resumable_root), 0, n=1)
    assert called == []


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
