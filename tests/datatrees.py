"""Tiny datasets in the real on-disk layouts, written by the data tests (``tests/test_data_*.py``)
and the other tests that need a dataset root.

* :func:`make_kitti`: KITTI raw (one drive, cameras 2 and 3, calibration with a known velodyne
  transform, one velodyne scan whose projection is :data:`VELO_EXPECTED`, one improved-GT png);
* :func:`make_folder`: the preprocessed folder format (two training scenes with ``cam.txt`` and a
  pseudo depth, two test images with GT in ``npy``, ``sparse_npz`` or ``points`` format);
* :func:`make_make3d`: Make3D Test134 (images and laser grids);
* helpers: :func:`write_lines`, :func:`texture`, :func:`aa_resize` (the reference resize), the
  folder DataModule of the bad-input tests (:func:`folder_dm`) and readers of check results and
  data warnings.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

from dcpi.data import FolderDataModule
from dcpi.data.io import DataWarning
from tests.conftest import TINY_SYNTHETIC

#: the real split files (``../shared/data/splits``); the tests that read them skip without them
SPLITS = Path(__file__).resolve().parents[2] / "shared/data/splits"
TRAIN_KEYS = {"frames", "frames_aug", "frame_ids", "K", "K_scales", "flipped", "index"}
TEST_KEYS = {"image", "depth_gt", "K", "index"}
#: the stored resolution of the session's tiny synthetic set (tests/conftest.py)
SH, SW = TINY_SYNTHETIC["height"], TINY_SYNTHETIC["width"]

# ---------------------------------------------------------------------------------------------
# KITTI raw
# ---------------------------------------------------------------------------------------------
DATE, DRIVE = "2011_09_26", "2011_09_26_drive_0001_sync"
FOLDER = f"{DATE}/{DRIVE}"
KH, KW = 40, 120  # KITTI-like image size (S_rect_02 = 120 40)
F2, CX2, CY2 = 50.0, 60.0, 20.0  # P_rect_02
F3, CX3, CY3 = 52.0, 58.0, 21.0  # P_rect_03
VELO_T = (0.0, 0.0, 1.0)  # camera z = velodyne x + 1: projective depth != velodyne x


def fmt_numbers(vals) -> str:
    """The numbers of ``vals`` as a KITTI calibration file writes them."""
    return " ".join(f"{v:.6e}" for v in np.ravel(vals))


def write_kitti_calib(d: Path, p_rect_02=None) -> None:
    eye = np.eye(3)
    P2 = np.array([[F2, 0, CX2, 0], [0, F2, CY2, 0], [0, 0, 1, 0]]) if p_rect_02 is None else p_rect_02
    P3 = np.array([[F3, 0, CX3, -F3 * 0.54], [0, F3, CY3, 0], [0, 0, 1, 0]])
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for c in range(4):
        lines += [
            f"S_0{c}: {fmt_numbers([1392, 512])}", f"K_0{c}: {fmt_numbers(eye * 700)}", f"D_0{c}: {fmt_numbers(np.zeros(5))}",
            f"R_0{c}: {fmt_numbers(eye)}", f"T_0{c}: {fmt_numbers(np.zeros(3))}", f"S_rect_0{c}: {fmt_numbers([KW, KH])}",
            f"R_rect_0{c}: {fmt_numbers(eye)}",
            f"P_rect_0{c}: {fmt_numbers(P2 if c in (0, 2) else P3)}",
        ]
    d.mkdir(parents=True, exist_ok=True)
    (d / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    # velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd)
    R = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    (d / "calib_velo_to_cam.txt").write_text(
        "calib_time: 15-Mar-2012 11:37:16\n"
        f"R: {fmt_numbers(R)}\nT: {fmt_numbers(VELO_T)}\n"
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


def texture(rng, h, w):
    """A smooth random RGB texture (uint8, h x w x 3)."""
    base = rng.integers(0, 256, size=(h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(base, (w, h), interpolation=cv2.INTER_LINEAR)


def make_kitti(root: Path, n_frames: int = 5, seed: int = 0) -> Path:
    """A KITTI raw tree at ``root``: :data:`FOLDER` with ``n_frames`` frames of cameras 2 and 3, the
    velodyne scan :data:`VELO_POINTS` and an improved-GT png (12.25 m at (10, 20)) for frame 2."""
    rng = np.random.default_rng(seed)
    write_kitti_calib(root / DATE)
    drive = root / DATE / DRIVE
    for cam in (2, 3):
        d = drive / f"image_0{cam}" / "data"
        d.mkdir(parents=True)
        for i in range(n_frames):
            cv2.imwrite(str(d / f"{i:010d}.png"), texture(rng, KH, KW))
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
    """``lines`` written to ``path`` (parents made), one per line."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(l + "\n" for l in lines))
    return path


# ---------------------------------------------------------------------------------------------
# the folder format, Make3D
# ---------------------------------------------------------------------------------------------
FH, FW = 24, 80  # folder-format stored images
FOLDER_K = np.array([[40.0, 0, 39.5], [0, 40.0, 11.5], [0, 0, 1]])


def make_folder(root: Path, gt_format: str = "npy", seed: int = 0, gt_hw=(FH, FW)) -> Path:
    """A folder-format set at ``root``: scenes scene_a (6 frames) and scene_b (4) with
    :data:`FOLDER_K` and a ``leres_depth`` pseudo depth, train.txt / val.txt, and two test images
    whose GT (``gt_format``, stored at ``gt_hw``) is 4.5 + i at (3, 5) and 30 at the bottom right."""
    rng = np.random.default_rng(seed)
    for scene, n in (("scene_a", 6), ("scene_b", 4)):
        d = root / "training" / scene
        (d / "leres_depth").mkdir(parents=True)
        np.savetxt(d / "cam.txt", FOLDER_K)
        for i in range(n):
            cv2.imwrite(str(d / f"{i:06d}.jpg"), texture(rng, FH, FW))
            cv2.imwrite(str(d / "leres_depth" / f"{i:06d}.png"), rng.integers(1, 60000, (FH, FW)).astype(np.uint16))
    write_lines(root / "train.txt", ["scene_a", "scene_b"])
    write_lines(root / "val.txt", ["scene_b"])
    t = root / "testing"
    (t / "color").mkdir(parents=True)
    (t / "depth").mkdir()
    for i in range(2):
        cv2.imwrite(str(t / "color" / f"{i:06d}.jpg"), texture(rng, FH, FW))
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
    """A Make3D Test134 tree at ``root``: one image and one 55x305 laser grid per name (depth 1 + k + col/100)."""
    from scipy.io import savemat

    rng = np.random.default_rng(0)
    (root / "Test134").mkdir(parents=True)
    (root / "Gridlaserdata").mkdir()
    for k, n in enumerate(names):
        cv2.imwrite(str(root / "Test134" / f"img-{n}.jpg"), texture(rng, *hw))
        g = np.zeros((55, 305, 4))
        g[:, :, 3] = 1.0 + k + np.arange(305)[None] / 100.0
        savemat(root / "Gridlaserdata" / f"depth_sph_corr-{n}.mat", {"Position3DGrid": g})
    return root


def aa_resize(img: np.ndarray, h: int, w: int) -> torch.Tensor:
    """Reference: antialiased bilinear resize on uint8, then [0,1] float (3,h,w)."""
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None]
    y = torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", antialias=True)
    return y[0].float() / 255


# ---------------------------------------------------------------------------------------------
# the bad-input tests of the folder format
# ---------------------------------------------------------------------------------------------
#: test intrinsics given so that the nominal-K warning does not mix with the ones looked for
TEST_K = [0.5, 1.6, 0.5, 0.5]


def folder_dm(root: Path, **kw) -> FolderDataModule:
    """A FolderDataModule on ``root`` at 16x48 with :data:`TEST_K`, no workers, ``kw`` on top."""
    return FolderDataModule(str(root), height=16, width=48, num_workers=0, test_intrinsics=TEST_K, **kw)


def warnings_of(problems) -> dict:
    """{path: problem} of the warnings of a data check."""
    return {p.path: p.problem for p in problems if p.severity == "warning"}


def errors_of(problems) -> dict:
    """{path: problem} of the errors of a data check."""
    return {p.path: p.problem for p in problems if p.severity == "error"}


def data_warnings(fn):
    """(result of ``fn()``, the DataWarning messages it issued)."""
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        out = fn()
    return out, [str(w.message) for w in rec if issubclass(w.category, DataWarning)]


def restore_at(scene_dir: Path, factor: float) -> tuple[int, int]:
    """Re-store every frame of a scene at ``factor`` times its size (cam.txt left as it is)."""
    for p in sorted(scene_dir.glob("*.jpg")):
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA))
    return cv2.imread(str(next(scene_dir.glob("*.jpg")))).shape[:2]
