"""File readers shared by the datasets; every failure raises :class:`DatasetError` naming the file.

Images are read with OpenCV (``cv2.imread``, EXIF orientation ignored so the pixels are the
ones stored, as PIL sees them) and kept as uint8 until they have been resized, see
:mod:`dcpi.data.transforms`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence, Union

import cv2
import numpy as np

__all__ = [
    "DatasetError",
    "IMAGE_EXTS",
    "read_image",
    "read_mask",
    "read_intrinsics_txt",
    "read_pose_txt",
    "read_kitti_calib",
    "calib_array",
    "read_velodyne",
    "read_depth_png",
    "read_dense_npy",
    "read_sparse_npz",
    "read_points_npy",
    "rasterize_points",
    "list_dir",
    "listing",
]

PathLike = Union[str, os.PathLike]

#: Image file extensions recognised in the folder layouts (lower case).
IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class DatasetError(ValueError):
    """Bad or missing dataset input. The message always names the offending file or folder."""


def list_dir(path: PathLike) -> list[str]:
    """Names in a directory (one ``os.listdir``), or a :class:`DatasetError` naming it."""
    try:
        return os.listdir(path)
    except FileNotFoundError:
        raise DatasetError(f"missing directory {path}") from None
    except NotADirectoryError:
        raise DatasetError(f"expected a directory, found a file: {path}") from None


def listing(head: str, items: Sequence[str], limit: int = 10) -> str:
    """An error message: ``head`` and the first ``limit`` items, one per line."""
    more = f"\n  ... and {len(items) - limit} more" if len(items) > limit else ""
    return head + ":\n  " + "\n  ".join(items[:limit]) + more


_IMREAD_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


def read_image(path: PathLike, bgr: bool = False) -> np.ndarray:
    """(H,W,3) uint8 image, RGB order (BGR with ``bgr=True``, which saves one conversion).

    ``cv2.imread`` returns None for a missing, truncated-beyond-repair or non-image file; that
    becomes a :class:`DatasetError` naming the path.
    """
    img = cv2.imread(os.fspath(path), _IMREAD_FLAGS)
    if img is None:
        if not os.path.exists(path):
            raise DatasetError(f"missing image file {path}")
        raise DatasetError(f"cannot decode image {path} (corrupt or not an image)")
    if not bgr:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def read_mask(path: PathLike) -> np.ndarray:
    """(H,W) bool mask from a png/jpg: nonzero (in any channel) = True."""
    m = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        if not os.path.exists(path):
            raise DatasetError(f"missing mask file {path}")
        raise DatasetError(f"cannot decode mask {path} (corrupt or not an image)")
    if m.ndim == 3:
        m = m.max(axis=2)
    return m > 0


def _read_text(path: PathLike, what: str) -> str:
    """The text of a small metadata file, or a DatasetError naming the file."""
    try:
        return Path(path).read_text()
    except FileNotFoundError:
        raise DatasetError(f"missing {what} file {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read {what} file {path}: {e}") from None


def _read_numbers(path: PathLike, what: str) -> np.ndarray:
    text = _read_text(path, what)
    try:
        vals = np.array([float(t) for t in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError as e:
        raise DatasetError(f"malformed {what} file {path}: non-numeric entry ({e})") from None
    return vals


def read_intrinsics_txt(path: PathLike) -> np.ndarray:
    """``cam.txt``: a 3x3 K (9 numbers, row major), in pixels of the stored images."""
    vals = _read_numbers(path, "intrinsics")
    if vals.size != 9:
        raise DatasetError(f"malformed intrinsics file {path}: expected 9 numbers (a 3x3 K), got {vals.size}")
    K = vals.reshape(3, 3)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DatasetError(
            f"malformed intrinsics file {path}: expected [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}"
        )
    return K.astype(np.float32)


def read_pose_txt(path: PathLike) -> np.ndarray:
    """A 4x4 (16 numbers) or 3x4 (12 numbers) rigid transform, returned as 4x4 float32."""
    vals = _read_numbers(path, "pose")
    if vals.size == 12:
        vals = np.concatenate([vals, [0.0, 0.0, 0.0, 1.0]])
    if vals.size != 16 or not np.all(np.isfinite(vals)):
        raise DatasetError(f"malformed pose file {path}: expected 16 (4x4) or 12 (3x4) numbers, got {vals.size}")
    return vals.reshape(4, 4).astype(np.float32)


def read_kitti_calib(path: PathLike) -> dict:
    """A KITTI calibration file (``key: values`` lines) -> {key: float64 array | str}.

    Values that parse as numbers become 1-D arrays; others (``calib_time: 09-Jan-2012 ...``)
    stay strings. A line without ``:`` is an error naming the file and line.
    """
    text = _read_text(path, "calibration")
    data: dict = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise DatasetError(f"malformed calibration file {path}, line {lineno}: expected 'key: values', got {line!r}")
        key, value = line.split(":", 1)
        key, value = key.strip(), value.strip()
        try:
            data[key] = np.array([float(t) for t in value.split()], dtype=np.float64)
        except ValueError:
            data[key] = value
    if not data:
        raise DatasetError(f"malformed calibration file {path}: empty")
    return data


def calib_array(calib: dict, key: str, size: int, path: PathLike) -> np.ndarray:
    """``calib[key]`` checked to be numeric with ``size`` entries (else an error naming file and key)."""
    if key not in calib:
        raise DatasetError(f"malformed calibration file {path}: missing key {key!r}")
    v = calib[key]
    if not isinstance(v, np.ndarray) or v.size != size or not np.all(np.isfinite(v)):
        got = v.size if isinstance(v, np.ndarray) else repr(v)
        raise DatasetError(f"malformed calibration file {path}: {key!r} must have {size} numbers, got {got}")
    return v


def read_velodyne(path: PathLike) -> np.ndarray:
    """KITTI velodyne scan: (N,4) float32 ``x (forward), y (left), z (up), reflectance``."""
    try:
        raw = np.fromfile(os.fspath(path), dtype=np.float32)
    except FileNotFoundError:
        raise DatasetError(f"missing velodyne file {path}") from None
    if raw.size % 4:
        raise DatasetError(f"malformed velodyne file {path}: {raw.size} floats is not a multiple of 4")
    return raw.reshape(-1, 4)


def read_depth_png(path: PathLike, scale: float = 256.0) -> np.ndarray:
    """KITTI depth png (uint16, depth * 256; 0 = invalid) -> (H,W) float32 metres."""
    d = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        if not os.path.exists(path):
            raise DatasetError(f"missing depth file {path}")
        raise DatasetError(f"cannot decode depth png {path}")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise DatasetError(f"depth png {path} must be single-channel uint16 (depth*256), got {d.dtype} {d.shape}")
    return d.astype(np.float32) / np.float32(scale)


def _load_npy(path: PathLike) -> np.ndarray:
    try:
        return np.load(os.fspath(path), allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"missing GT file {path}") from None
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"cannot read .npy file {path}: {e}") from None


def _check_size(arr: np.ndarray, path: PathLike, size: Optional[Sequence[int]], ref_hw: Optional[Sequence[int]]):
    h, w = arr.shape
    if size is not None:
        if (h, w) != tuple(size):
            raise DatasetError(f"GT file {path} has size {h}x{w} (HxW), expected {size[0]}x{size[1]} (gt_size)")
    elif ref_hw is not None:
        rh, rw = ref_hw
        if abs(h / w - rh / rw) > 0.02 * (rh / rw):
            raise DatasetError(
                f"GT file {path} has size {h}x{w} (HxW), whose aspect ratio does not match the image ({rh}x{rw})"
            )


def read_dense_npy(path: PathLike, size: Optional[Sequence[int]] = None, ref_hw: Optional[Sequence[int]] = None) -> np.ndarray:
    """Dense depth ``.npy`` of shape (H,W) or (1,H,W) -> (H,W) float32 (0 = invalid).

    ``size`` (H,W), if given, must match exactly; otherwise the aspect ratio must match ``ref_hw``.
    """
    d = _load_npy(path)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise DatasetError(f"dense GT file {path} must have shape (H,W) or (1,H,W), got {d.shape}")
    _check_size(d, path, size, ref_hw)
    d = np.nan_to_num(d.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return d


def read_sparse_npz(path: PathLike, size: Optional[Sequence[int]] = None, ref_hw: Optional[Sequence[int]] = None) -> np.ndarray:
    """DDAD GT: a scipy sparse matrix saved with ``scipy.sparse.save_npz`` -> dense (H,W) float32."""
    from scipy import sparse

    try:
        m = sparse.load_npz(os.fspath(path))
    except FileNotFoundError:
        raise DatasetError(f"missing GT file {path}") from None
    except (ValueError, OSError, KeyError, EOFError) as e:
        raise DatasetError(f"cannot read sparse .npz GT file {path}: {e}") from None
    d = np.asarray(m.toarray(), dtype=np.float32)
    if d.ndim != 2:
        raise DatasetError(f"sparse GT file {path} must hold a 2-D matrix, got {d.shape}")
    _check_size(d, path, size, ref_hw)
    return d


def read_points_npy(path: PathLike) -> np.ndarray:
    """Point-list GT (nuScenes, Waymo): ``.npy`` of shape (N,3) = (x, y, depth) in full-res pixels."""
    p = _load_npy(path)
    if p.ndim != 2 or p.shape[1] != 3:
        raise DatasetError(f"point-list GT file {path} must have shape (N,3) as (x, y, depth), got {p.shape}")
    return p.astype(np.float64)


def rasterize_points(points: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,3) ``(x, y, depth)`` -> (H,W) float32 depth map, 0 = invalid, nearest depth wins.

    Uses :func:`dcpi.eval.gt.points_to_depth_map` (one convention for the whole project:
    coordinates rounded to the nearest pixel centre, out-of-image and non-positive depths dropped).
    """
    from dcpi.eval.gt import points_to_depth_map

    return points_to_depth_map(points, height, width)
