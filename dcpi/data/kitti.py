"""KITTI raw in the Monodepth2 layout, the Eigen GT (velodyne) and the improved GT (benchmark).

Layout (``data_root``)::

    <date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt
    <date>/<date>_drive_XXXX_sync/image_02/data/%010d.jpg|png     (left,  side "l")
    <date>/<date>_drive_XXXX_sync/image_03/data/%010d.jpg|png     (right, side "r")
    <date>/<date>_drive_XXXX_sync/velodyne_points/data/%010d.bin
    <date>/<date>_drive_XXXX_sync/proj_depth/groundtruth/image_0X/%010d.png   (uint16 / 256)

Split files list ``<date>/<drive>_sync <frame> <l|r>`` (see :mod:`dcpi.data.splits`).

Intrinsics are the 3x3 part of ``P_rect_02`` / ``P_rect_03`` of each date's
``calib_cam_to_cam.txt`` (in pixels of the rectified full-resolution image), scaled to the
training resolution with the pixel-centre convention -- not Monodepth2's hard-coded normalised K.

Command line: ``python -m dcpi.data.kitti export-gt --data-root R --split-file F --out gt_depths.npz --split eigen``.
"""
from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from ..gt_file import GTFileError, read_gt_file, write_gt_file
from .base import SequenceDataset, TestItem, TrainItem, check_missing, index_problems, read_pseudo_depth
from .io import (
    DatasetError,
    calib_array,
    check_dir,
    check_test_gt,
    listing,
    read_depth_png,
    read_image,
    read_kitti_calib,
    read_velodyne,
    warn_nonfinite,
)
from .splits import SplitLine, drop_duplicate_lines, entry_outside, read_split_file

log = logging.getLogger(__name__)

__all__ = [
    "KittiCalib",
    "read_calib_dir",
    "generate_depth_map",
    "export_gt_depths",
    "KittiRawDataset",
    "GT_SOURCES",
]

GT_SOURCES = ("auto", "velodyne", "benchmark", "npz", "none")


class KittiCalib:
    """Calibration of one KITTI date folder (``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt``)."""

    def __init__(self, calib_dir: os.PathLike | str):
        self.dir = Path(calib_dir)
        self.cam_path = self.dir / "calib_cam_to_cam.txt"
        self.velo_path = self.dir / "calib_velo_to_cam.txt"
        self.cam2cam = read_kitti_calib(self.cam_path)
        self._velo2cam: dict | None = None

    def P_rect(self, cam: int) -> np.ndarray:
        """(3,4) rectified projection matrix of camera ``cam`` (0..3)."""
        return calib_array(self.cam2cam, f"P_rect_0{cam}", 12, self.cam_path).reshape(3, 4)

    def K(self, cam: int) -> np.ndarray:
        """(3,3) intrinsics of camera ``cam``: the left 3x3 block of ``P_rect_0{cam}``."""
        return self.P_rect(cam)[:, :3].astype(np.float32)

    def R_rect(self) -> np.ndarray:
        return calib_array(self.cam2cam, "R_rect_00", 9, self.cam_path).reshape(3, 3)

    def image_shape(self, cam: int) -> tuple[int, int]:
        """(H, W) of the rectified image, from ``S_rect_0{cam}`` (stored as W H)."""
        s = calib_array(self.cam2cam, f"S_rect_0{cam}", 2, self.cam_path)
        w, h = s.astype(np.int32)
        return int(h), int(w)

    def velo2cam(self) -> np.ndarray:
        """(4,4) ``[R T; 0 1]`` from ``calib_velo_to_cam.txt``."""
        if self._velo2cam is None:
            self._velo2cam = read_kitti_calib(self.velo_path)
        R = calib_array(self._velo2cam, "R", 9, self.velo_path).reshape(3, 3)
        T = calib_array(self._velo2cam, "T", 3, self.velo_path)
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = T
        return M

    def P_velo2im(self, cam: int) -> np.ndarray:
        """(3,4) ``P_rect . R_rect . velo2cam`` (Monodepth2 / KITTI devkit)."""
        R_cam2rect = np.eye(4)
        R_cam2rect[:3, :3] = self.R_rect()
        return self.P_rect(cam) @ R_cam2rect @ self.velo2cam()


def read_calib_dir(calib_dir: os.PathLike | str) -> KittiCalib:
    return KittiCalib(calib_dir)


def generate_depth_map(
    calib_dir: os.PathLike | str | KittiCalib,
    velo_path: os.PathLike | str,
    cam: int = 2,
    vel_depth: bool = True,
) -> np.ndarray:
    """Project a velodyne scan into camera ``cam``: the Eigen-protocol GT depth map (H,W) float32.

    Follows Monodepth2's ``kitti_utils.generate_depth_map`` step by step:

    1. ``P_velo2im = P_rect_0{cam} . R_rect_00 (4x4) . [R T; 0 1]``; image size from ``S_rect_0{cam}``.
    2. Load (N,4) float32 points, set the 4th (reflectance) column to 1 (homogeneous), keep
       points with ``x >= 0`` (in front of the velodyne; an approximation of "in front of the
       camera").
    3. Project, divide by the third coordinate; with ``vel_depth`` (what ``export_gt_depth.py``
       uses for the Eigen split) the depth is the point's velodyne ``x`` (forward) coordinate,
       otherwise the projective depth.
    4. ``u, v = round(.) - 1`` (numpy round, half to even; "minus 1 to match the KITTI MATLAB
       code"), keep ``0 <= u < W`` and ``0 <= v < H``.
    5. Several points on one pixel: the nearest (smallest depth) wins; negative depths -> 0.

    One difference: Monodepth2 finds duplicates with ``sub2ind = row*(W-1) + col - 1``, which
    also merges pixel ``(r, W-1)`` with ``(r+1, 0)``; we merge true duplicates only. The two
    results differ only in the first and last image columns, which the Garg crop excludes.
    """
    calib = calib_dir if isinstance(calib_dir, KittiCalib) else KittiCalib(calib_dir)
    H, W = calib.image_shape(cam)
    P = calib.P_velo2im(cam)
    velo = read_velodyne(velo_path).copy()
    velo[:, 3] = 1.0
    velo = velo[velo[:, 0] >= 0, :]
    pts = (P @ velo.T).T  # float64 (N,3)
    pts[:, :2] = pts[:, :2] / pts[:, 2:3]
    if vel_depth:
        pts[:, 2] = velo[:, 0]
    pts[:, 0] = np.round(pts[:, 0]) - 1
    pts[:, 1] = np.round(pts[:, 1]) - 1
    ok = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] < W) & (pts[:, 1] < H)
    pts = pts[ok]
    depth = np.full(H * W, np.inf)
    idx = pts[:, 1].astype(np.int64) * W + pts[:, 0].astype(np.int64)
    np.minimum.at(depth, idx, pts[:, 2])
    depth[np.isinf(depth)] = 0.0
    depth[depth < 0] = 0.0
    return depth.reshape(H, W).astype(np.float32)


def _frame_name(frame: int, ext: str) -> str:
    return f"{frame:010d}{ext}"


class _DirCache:
    """One ``os.listdir`` per directory (index building checks ~10^5 files)."""

    def __init__(self):
        self._c: dict[str, set] = {}

    def names(self, d: Path) -> set:
        key = os.fspath(d)
        if key not in self._c:
            try:
                self._c[key] = set(os.listdir(key))
            except (FileNotFoundError, NotADirectoryError):
                self._c[key] = set()
        return self._c[key]

    def find(self, d: Path, frame: int, exts: Sequence[str]) -> Path | None:
        names = self.names(d)
        for ext in exts:
            n = _frame_name(frame, ext)
            if n in names:
                return d / n
        return None


def _gt_source_for(split_file: Path, gt: str, gt_depths_path: str | None) -> str:
    if gt not in GT_SOURCES:
        raise ValueError(f"gt must be one of {GT_SOURCES}, got {gt!r}")
    if gt != "auto":
        return gt
    if gt_depths_path is not None:
        return "npz"
    return "benchmark" if "benchmark" in split_file.parent.name else "velodyne"


class _KittiData(SequenceDataset):
    """What :class:`KittiRawDataset` (train/val snippets) and :class:`KittiTestDataset` (Eigen
    test images with GT) share: the split file, the calibration and the index. KITTI raw
    (Monodepth2 layout).

    Args:
        data_root: the KITTI raw root (date folders).
        split_file: a Monodepth2 split file (e.g. ``splits/eigen_zhou/train_files.txt``).
        split: ``"train"`` / ``"val"`` (snippets, batch-contract train keys) or ``"test"``; set
            by the subclass.
        height, width, frame_ids, stride, num_scales, augment, flip_p, jitter_p: see
            :class:`~dcpi.data.base.SequenceDataset`.
        img_ext: ``"auto"`` (``.jpg`` if present, else ``.png``, per file), ``".jpg"`` or ``".png"``.
        gt: test GT source: ``"velodyne"`` (Eigen: projected raw scans), ``"benchmark"``
            (``proj_depth/groundtruth`` pngs), ``"npz"`` (an exported ``gt_depths.npz``, one map
            per split line), ``"none"`` or ``"auto"`` (npz if ``gt_depths_path`` is given,
            benchmark for a split folder named ``*benchmark*``, else velodyne).
        gt_depths_path: the exported ``gt_depths.npz`` for ``gt="npz"``.
        allow_missing_neighbors: use the centre frame where a neighbour is missing (the official
            DCPI behaviour, with a logged warning) instead of raising at index build time.
        pseudo_depth: the pseudo-depth folder inside each image folder (train/val samples), e.g.
            ``"leres_depth"``: ``<date>/<drive>_sync/image_0X/data/leres_depth/<frame>.png``, where
            the release's LeReS script (run on a folder of images) writes it; the layout
            :class:`~dcpi.data.folder.FolderDataset` reads for its scene folders. ``None``: none.
    """

    def __init__(
        self,
        data_root: str,
        split_file: str,
        split: str = "train",
        height: int = 192,
        width: int = 640,
        frame_ids: Sequence[int] = (0, -1, 1),
        stride: int = 1,
        num_scales: int = 4,
        img_ext: str = "auto",
        gt: str = "auto",
        gt_depths_path: str | None = None,
        augment: bool | None = None,
        flip_p: float = 0.5,
        jitter_p: float = 0.5,
        allow_missing_neighbors: bool = False,
        pseudo_depth: str | None = None,
    ):
        super().__init__(split, height, width, frame_ids, stride, num_scales, augment, flip_p, jitter_p)
        self.root = check_dir(data_root, "KITTI raw root (data_root)")
        self.pseudo_depth = pseudo_depth
        self.split_file = Path(split_file)
        if img_ext not in ("auto", ".jpg", ".png", "jpg", "png"):
            raise ValueError(f"img_ext must be 'auto', '.jpg' or '.png', got {img_ext!r}")
        self.exts = (".jpg", ".png") if img_ext == "auto" else ("." + img_ext.lstrip("."),)
        self.allow_missing_neighbors = allow_missing_neighbors
        self.lines = read_split_file(self.split_file, columns=3)
        outside = [f"line {ln.lineno}: {why}" for ln in self.lines if (why := entry_outside(self.root, ln.folder))]
        if outside:
            raise DatasetError(listing(f"split file {self.split_file}: {len(outside)} entr(y/ies) outside the KITTI "
                                       f"root {self.root}", outside), self.split_file)
        if split != "test":  # a test split stays line for line with its gt_depths.npz
            self.lines = drop_duplicate_lines(self.lines, self.split_file)
        self._map_of_line = {ln.lineno: k for k, ln in enumerate(self.lines)}
        self.gt_source = _gt_source_for(self.split_file, gt, gt_depths_path) if split == "test" else "none"
        self._calib: dict[str, KittiCalib] = {}
        self._build_index()
        self._gt_maps = None
        self.gt_depths_path: Path | None = None
        if self.gt_source == "npz":
            if gt_depths_path is None:
                raise ValueError("gt='npz' needs gt_depths_path")
            self.gt_depths_path = Path(gt_depths_path)
            try:
                self._gt_maps = read_gt_file(self.gt_depths_path)  # never runs a pickle
            except FileNotFoundError:
                raise DatasetError(f"missing GT file {self.gt_depths_path}") from None
            except GTFileError as e:
                raise DatasetError(str(e), self.gt_depths_path) from None
            except (KeyError, ValueError, OSError) as e:
                raise DatasetError(f"cannot read GT file {self.gt_depths_path}: {e}", self.gt_depths_path) from None
            if len(self._gt_maps) != len(self.lines):
                raise DatasetError(
                    f"GT file {self.gt_depths_path} holds {len(self._gt_maps)} maps, split file {self.split_file} "
                    f"has {len(self.lines)} lines"
                )

    def calib(self, date: str) -> KittiCalib:
        if date not in self._calib:
            d = self.root / date
            if not d.is_dir():
                raise DatasetError(f"missing KITTI date folder {d} (needed for its calibration files)")
            self._calib[date] = KittiCalib(d)
        return self._calib[date]

    def _build_index(self) -> None:
        cache = _DirCache()
        offsets = self.offsets if self.split != "test" else [0]
        samples = []
        missing: list[str] = []
        missing_nb: list[str] = []
        Ks: dict = {}
        for ln in self.lines:
            date = ln.folder.split("/")[0]
            cam = ln.cam
            if (date, cam) not in Ks:
                try:
                    cal = self.calib(date)
                    Ks[date, cam] = cal.K(cam)  # validates the calibration at build time
                    if self.gt_source == "velodyne":
                        cal.velo2cam()
                except DatasetError as e:
                    if not index_problems([(e.path or str(self.root / date), str(e))]):
                        raise
                    Ks[date, cam] = None  # lenient index: the lines of this date are left out
            K = Ks[date, cam]
            if K is None:
                continue
            img_dir = self.root / ln.folder / f"image_0{cam}" / "data"
            paths = []
            for off in offsets:
                p = cache.find(img_dir, ln.frame + off, self.exts)
                if p is None:
                    ext = paths[0].suffix if paths and paths[0] is not None else self.exts[0]
                    want = img_dir / _frame_name(ln.frame + off, ext)
                    if off == 0:
                        missing.append(f"{want} (line {ln.lineno})")
                    else:
                        missing_nb.append(f"{want} (offset {off} of line {ln.lineno})")
                paths.append(p)
            gt_path = None
            if self.gt_source == "velodyne":
                d = self.root / ln.folder / "velodyne_points" / "data"
                gt_path = cache.find(d, ln.frame, (".bin",))
                if gt_path is None:
                    missing.append(f"{d / _frame_name(ln.frame, '.bin')} (velodyne GT, line {ln.lineno})")
            elif self.gt_source == "benchmark":
                d = self.root / ln.folder / "proj_depth" / "groundtruth" / f"image_0{cam}"
                gt_path = cache.find(d, ln.frame, (".png",))
                if gt_path is None:
                    missing.append(f"{d / _frame_name(ln.frame, '.png')} (benchmark GT, line {ln.lineno})")
            samples.append((ln, date, cam, K, paths, gt_path))
        check_missing(f"split file {self.split_file}", missing, missing_nb, self.allow_missing_neighbors)
        # lenient index only (check_missing recorded the missing files): leave those samples out
        samples = [smp for smp in samples if smp[4][0] is not None and (self.gt_source not in ("velodyne", "benchmark")
                                                                        or smp[5] is not None)]
        if not self.allow_missing_neighbors:
            samples = [smp for smp in samples if None not in smp[4]]
        if missing_nb:
            samples = [(ln, d, c, K, [p if p is not None else ps[0] for p in ps], g) for ln, d, c, K, ps, g in samples]
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)


class KittiRawDataset(_KittiData):
    """KITTI raw training and validation snippets (``split`` ``"train"`` or ``"val"``): the
    train/val sample contract of ``docs/batch.md`` (optional ``pseudo_depth``). The arguments are
    those of :class:`_KittiData`; the Eigen test set is :class:`KittiTestDataset`."""

    def __init__(self, data_root: str, split_file: str, split: Literal["train", "val"] = "train", *args, **kwargs):
        if split not in ("train", "val"):
            raise ValueError(f"KittiRawDataset holds the train/val snippets (split 'train' or 'val', got {split!r}); "
                             "the test set is KittiTestDataset")
        super().__init__(data_root, split_file, split, *args, **kwargs)

    def _load_train(self, index: int) -> TrainItem:
        ln, date, cam, K, paths, _ = self.samples[index]
        item = TrainItem(images=[read_image(p) for p in paths], K=K, paths=[str(p) for p in paths])
        if self.pseudo_depth:
            target = Path(paths[0])
            item.pseudo_depth = read_pseudo_depth(target.parent / self.pseudo_depth / f"{target.stem}.png")
        return item

    def sample_paths(self, index: int) -> list[str]:
        return [str(p) for p in self.samples[index][4]]


class KittiTestDataset(_KittiData):
    """KITTI raw test images with their GT (``gt``: velodyne / benchmark / npz): the test sample
    contract of ``docs/batch.md``. Arguments as :class:`_KittiData` (without ``split``)."""

    def __init__(self, data_root: str, split_file: str, *args, **kwargs):
        super().__init__(data_root, split_file, "test", *args, **kwargs)

    def _load_test(self, index: int) -> TestItem:
        ln, date, cam, K, paths, gt_path = self.samples[index]
        image = read_image(paths[0])
        if self.gt_source == "velodyne":
            depth = check_test_gt(generate_depth_map(self.calib(date), gt_path, cam, vel_depth=True), gt_path)
        elif self.gt_source == "benchmark":
            depth = check_test_gt(read_depth_png(gt_path), gt_path)
        elif self.gt_source == "npz":
            k = self._map_of_line[ln.lineno]  # == index unless a lenient index left samples out
            src = f"{self.gt_depths_path} (map {k}, split line {ln.lineno})"
            raw = self._gt_maps[k]
            raw = np.asarray(raw["depth_gt"] if isinstance(raw, dict) and "depth_gt" in raw else raw)
            if not np.issubdtype(raw.dtype, np.number):
                raise DatasetError(f"GT {src} has dtype {raw.dtype}, expected a depth map", self.gt_depths_path)
            depth = warn_nonfinite(raw.astype(np.float32), src, "GT")
            if depth.ndim == 3:
                depth = depth[0]
            try:
                check_test_gt(depth, src)
            except DatasetError as e:
                raise DatasetError(str(e), self.gt_depths_path) from None
        else:
            depth = np.zeros(image.shape[:2], np.float32)
        if depth.shape != image.shape[:2]:
            src = gt_path if gt_path is not None else self.gt_depths_path
            raise DatasetError(
                f"GT {src} has size {depth.shape[0]}x{depth.shape[1]}, the image {paths[0]} "
                f"{image.shape[0]}x{image.shape[1]}"
            )
        return TestItem(image=image, K=K, depth_gt=depth, path=str(paths[0]))

    def sample_paths(self, index: int) -> list[str]:
        _, _, _, _, paths, gt_path = self.samples[index]
        return [str(paths[0]), str(gt_path) if gt_path is not None else str(self.gt_depths_path or "")]


def export_gt_depths(
    data_root: str | os.PathLike,
    split_file: str | os.PathLike,
    out_path: str | os.PathLike,
    split: str = "eigen",
) -> Path:
    """Write ``gt_depths.npz``: one (H,W) float32 map per split line, in split order, in the
    pickle-free format of :mod:`dcpi.gt_file` (``layout`` "per_sample" when the images differ in
    size, as in the Eigen split, else "stacked" with an (N,H,W) ``data``).

    ``split="eigen"``: projected raw velodyne scans (:func:`generate_depth_map` with the
    velodyne-x depth, as Monodepth2's ``export_gt_depth.py``); ``"eigen_benchmark"``: the
    improved GT pngs ``proj_depth/groundtruth/image_0X/%010d.png`` (uint16 / 256). The camera is
    the line's side (Monodepth2 always uses image_02; all Eigen test lines are ``l``).
    """
    if split not in ("eigen", "eigen_benchmark"):
        raise ValueError(f"split must be 'eigen' or 'eigen_benchmark', got {split!r}")
    root = Path(data_root)
    lines: list[SplitLine] = read_split_file(split_file)
    calibs: dict[str, KittiCalib] = {}
    maps = []
    for ln in lines:
        if ln.frame is None:
            raise DatasetError(f"split file {split_file}, line {ln.lineno}: no frame number")
        cam = ln.cam
        if split == "eigen":
            date = ln.folder.split("/")[0]
            if date not in calibs:
                calibs[date] = KittiCalib(root / date)
            velo = root / ln.folder / "velodyne_points" / "data" / _frame_name(ln.frame, ".bin")
            maps.append(check_test_gt(generate_depth_map(calibs[date], velo, cam, vel_depth=True), velo))
        else:
            png = root / ln.folder / "proj_depth" / "groundtruth" / f"image_0{cam}" / _frame_name(ln.frame, ".png")
            maps.append(check_test_gt(read_depth_png(png), png))
    out = write_gt_file(out_path, maps)
    log.info("wrote %d GT maps to %s", len(maps), out)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dcpi.data.kitti", description="KITTI raw utilities")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("export-gt", help="export gt_depths.npz for the eigen / eigen_benchmark test split")
    p.add_argument("--data-root", required=True, help="KITTI raw root (date folders)")
    p.add_argument("--split-file", required=True, help="split file, e.g. splits/eigen/test_files.txt")
    p.add_argument("--out", required=True, help="output .npz path")
    p.add_argument("--split", default="eigen", choices=["eigen", "eigen_benchmark"])
    args = parser.parse_args(argv)
    if args.cmd == "export-gt":
        try:
            out = export_gt_depths(args.data_root, args.split_file, args.out, args.split)
        except DatasetError as e:
            print(f"error: {e}")
            return 1
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
