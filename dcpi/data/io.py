"""File readers shared by the datasets; every failure raises :class:`DatasetError` naming the file.

Images are read into memory and decoded with OpenCV (``cv2.imdecode``, EXIF orientation ignored
so the pixels are the ones stored, as PIL sees them) and kept as uint8 until they have been
resized, see :mod:`dcpi.data.transforms`. ``read_image(..., exif_orientation=True)`` (what
``predict`` reads user photos with) applies the EXIF Orientation tag instead, as photo viewers do.
A JPEG or PNG that is cut short is an error: libjpeg would decode the missing part as grey with
a warning that names no file. The check is the format's end marker (JPEG ``FF D9``, PNG
``IEND``) in the bytes already read, so it costs nothing; a JPEG with bytes after its end marker
(some cameras append data) is decoded by PIL as well, which reports a truncated file.

Text files (split files, scene lists, ``cam.txt``, calibration) are UTF-8; a UTF-8 or UTF-16
byte-order mark is honoured, anything else that is not UTF-8 is an error naming the file.

GT depth: NaN / inf become invalid (0) with a :class:`DataWarning` that names the file and the
fraction; :func:`check_test_gt` rejects test GT without any valid depth or not in metres.
"""
from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "DatasetError",
    "DataWarning",
    "data_warning",
    "collect_data_warnings",
    "read_text_file",
    "image_truncation",
    "check_test_gt",
    "warn_nonfinite",
    "IMAGE_EXTS",
    "read_image",
    "read_mask",
    "read_png_unchanged",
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
    "check_dir",
    "listing",
]

PathLike = str | os.PathLike

#: Image file extensions recognised in the folder layouts (lower case).
IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class DatasetError(ValueError):
    """Bad or missing dataset input. The message always names the offending file or folder.

    ``path`` (optional) is that file; ``problems`` (optional) lists ``(path, message)`` pairs when
    one error reports several problems (e.g. every missing frame of a scene list).
    """

    def __init__(self, message: str, path: PathLike | None = None,
                 problems: Sequence[tuple[str, str]] | None = None):
        super().__init__(message)
        self.path = os.fspath(path) if path is not None else None
        self.problems = list(problems) if problems else []


class DataWarning(UserWarning):
    """Dataset input that is used, but not as stored (e.g. NaN GT depth read as invalid)."""


def list_dir(path: PathLike) -> list[str]:
    """Names in a directory (one ``os.listdir``), or a :class:`DatasetError` naming it."""
    try:
        return os.listdir(path)
    except FileNotFoundError:
        raise DatasetError(f"missing directory {path}", path) from None
    except NotADirectoryError:
        raise DatasetError(f"expected a directory, found a file: {path}", path) from None


def check_dir(path: PathLike, what: str) -> Path:
    """``path`` as a Path if it is a folder; otherwise a :class:`DatasetError` that says what it
    is instead: missing, a file (or another non-folder), or a symbolic link to nothing. ``what``
    names it in the message (e.g. ``"dataset root (data_root)"``)."""
    p = Path(path)
    if p.is_dir():
        return p
    if p.is_file():
        raise DatasetError(f"{what} {p} is a file, not a folder", p)
    if p.exists():
        raise DatasetError(f"{what} {p} is not a folder (a device, socket or pipe)", p)
    if p.is_symlink():
        raise DatasetError(f"{what} {p} is a symbolic link to {os.readlink(p)}, which does not exist", p)
    raise DatasetError(f"missing {what} {p} (no such folder: {os.path.abspath(p)})", p)


def listing(head: str, items: Sequence[str], limit: int = 10) -> str:
    """An error message: ``head`` and the first ``limit`` items, one per line."""
    more = f"\n  ... and {len(items) - limit} more" if len(items) > limit else ""
    return head + ":\n  " + "\n  ".join(items[:limit]) + more


_IMREAD_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"  # chunk type + CRC of the (empty) last chunk


def _read_bytes(path: PathLike, what: str) -> np.ndarray:
    """The whole file as a uint8 array (one read), or a DatasetError naming it."""
    try:
        buf = np.fromfile(os.fspath(path), dtype=np.uint8)
    except FileNotFoundError:
        raise DatasetError(f"missing {what} file {path}", path) from None
    except (OSError, ValueError) as e:
        raise DatasetError(f"cannot read {what} file {path}: {e}", path) from None
    if buf.size == 0:
        raise DatasetError(f"empty {what} file {path} (0 bytes)", path)
    return buf


def _pil_reports_truncation(data: bytes) -> str | None:
    import io as _io

    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - PIL comes with torchvision
        return "it does not end with the JPEG end-of-image marker"
    try:
        with Image.open(_io.BytesIO(data)) as im:
            im.load()
    except Exception as e:  # any decoder failure means the data is incomplete
        return f"no JPEG end-of-image marker at its end, and PIL: {e}"
    return None


def image_truncation(buf: np.ndarray | bytes) -> str | None:
    """Why an encoded JPEG / PNG is cut short, or None (also None for other formats).

    JPEG: it must end with the end-of-image marker ``FF D9`` (trailing zero padding allowed);
    otherwise PIL decodes it and decides (a JPEG with extra bytes after the marker is fine).
    PNG: the ``IEND`` chunk must be in the last bytes.
    """
    head = bytes(buf[:8])
    if head[:2] == _JPEG_SOI:
        tail = bytes(buf[-64:]).rstrip(b"\x00")
        if tail.endswith(_JPEG_EOI):
            return None
        return _pil_reports_truncation(bytes(buf))
    if head == _PNG_SIG:
        return None if _PNG_IEND in bytes(buf[-64:]) else "it has no IEND chunk at its end"
    return None


def _decode(path: PathLike, flags: int, what: str) -> np.ndarray:
    buf = _read_bytes(path, what)
    why = image_truncation(buf)
    if why is not None:
        raise DatasetError(f"truncated {what} file {path} ({buf.size} bytes; {why}): re-extract or re-download it", path)
    img = cv2.imdecode(buf, flags)
    if img is None:
        raise DatasetError(f"cannot decode {what} {path} (corrupt or not an image)", path)
    return img


def read_image(path: PathLike, bgr: bool = False, exif_orientation: bool = False) -> np.ndarray:
    """(H,W,3) uint8 image, RGB order (BGR with ``bgr=True``, which saves one conversion).

    ``exif_orientation``: rotate / mirror the pixels as the file's EXIF Orientation tag says, so
    that the image is the one a photo viewer displays (a portrait phone photo stored landscape
    comes back portrait). Off by default: the datasets read the pixels as stored (their
    intrinsics and GT refer to them); ``predict`` on user photos turns it on.

    A missing, empty, truncated (see :func:`image_truncation`) or undecodable file is a
    :class:`DatasetError` naming the path.
    """
    img = _decode(path, cv2.IMREAD_COLOR if exif_orientation else _IMREAD_FLAGS, "image")
    if not bgr:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def read_mask(path: PathLike) -> np.ndarray:
    """(H,W) bool mask from a png/jpg: nonzero (in any channel) = True."""
    m = _decode(path, cv2.IMREAD_UNCHANGED, "mask")
    if m.ndim == 3:
        m = m.max(axis=2)
    return m > 0


def read_png_unchanged(path: PathLike, what: str = "image") -> np.ndarray:
    """An image file as stored (any depth and channel count), e.g. a uint16 pseudo-depth png."""
    return _decode(path, cv2.IMREAD_UNCHANGED, what)


def read_text_file(path: PathLike, what: str) -> str:
    """The text of a small text file (split file, scene list, cam / calibration file).

    UTF-8, with an optional UTF-8 byte-order mark; UTF-16 with a byte-order mark is decoded too.
    Other encodings (and binary files) are a :class:`DatasetError` naming the file.
    """
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"missing {what} file {path}", path) from None
    except OSError as e:
        raise DatasetError(f"cannot read {what} file {path}: {e}", path) from None
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
        enc = "utf-16"
    else:
        enc = "utf-8-sig"
    try:
        text = raw.decode(enc)
    except UnicodeDecodeError as e:
        raise DatasetError(
            f"cannot read {what} file {path}: not {enc.replace('-sig', '')} text (byte {e.start}: "
            f"{raw[e.start:e.start + 4]!r}); save it as UTF-8", path,
        ) from None
    if "\x00" in text:
        raise DatasetError(f"cannot read {what} file {path}: it contains NUL bytes (UTF-16 without a "
                           "byte-order mark, or a binary file?); save it as UTF-8", path)
    return text


def _read_numbers(path: PathLike, what: str) -> np.ndarray:
    text = read_text_file(path, what)
    try:
        vals = np.array([float(t) for t in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError as e:
        raise DatasetError(f"malformed {what} file {path}: non-numeric entry ({e})", path) from None
    return vals


def _nonfinite_error(path: PathLike, what: str, vals: np.ndarray, field: str = "") -> DatasetError:
    bad = int(np.count_nonzero(~np.isfinite(vals)))
    where = f" {field}" if field else ""
    return DatasetError(f"malformed {what} file {path}:{where} {bad} of {vals.size} value(s) are NaN or inf", path)


def read_intrinsics_txt(path: PathLike) -> np.ndarray:
    """``cam.txt``: a 3x3 K (9 numbers, row major), in pixels of the stored images."""
    vals = _read_numbers(path, "intrinsics")
    if vals.size != 9:
        raise DatasetError(f"malformed intrinsics file {path}: expected 9 numbers (a 3x3 K), got {vals.size}", path)
    if not np.all(np.isfinite(vals)):
        raise _nonfinite_error(path, "intrinsics", vals)
    K = vals.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DatasetError(
            f"malformed intrinsics file {path}: expected [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}",
            path,
        )
    return K.astype(np.float32)


def read_pose_txt(path: PathLike) -> np.ndarray:
    """A 4x4 (16 numbers) or 3x4 (12 numbers) rigid transform, returned as 4x4 float32."""
    vals = _read_numbers(path, "pose")
    if vals.size == 12:
        vals = np.concatenate([vals, [0.0, 0.0, 0.0, 1.0]])
    if vals.size != 16:
        raise DatasetError(f"malformed pose file {path}: expected 16 (4x4) or 12 (3x4) numbers, got {vals.size}", path)
    if not np.all(np.isfinite(vals)):
        raise _nonfinite_error(path, "pose", vals)
    return vals.reshape(4, 4).astype(np.float32)


def read_kitti_calib(path: PathLike) -> dict:
    """A KITTI calibration file (``key: values`` lines) -> {key: float64 array | str}.

    Values that parse as numbers become 1-D arrays; others (``calib_time: 09-Jan-2012 ...``)
    stay strings. A line without ``:`` is an error naming the file and line.
    """
    text = read_text_file(path, "calibration")
    data: dict = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise DatasetError(f"malformed calibration file {path}, line {lineno}: expected 'key: values', got {line!r}", path)
        key, value = line.split(":", 1)
        key, value = key.strip(), value.strip()
        try:
            arr = np.array([float(t) for t in value.split()], dtype=np.float64)
        except ValueError:
            data[key] = value
            continue
        if not np.all(np.isfinite(arr)):
            raise DatasetError(f"malformed calibration file {path}, line {lineno}: {key!r} has NaN or inf values", path)
        data[key] = arr
    if not data:
        raise DatasetError(f"malformed calibration file {path}: empty", path)
    return data


def calib_array(calib: dict, key: str, size: int, path: PathLike) -> np.ndarray:
    """``calib[key]`` checked to be numeric with ``size`` entries (else an error naming file and key)."""
    if key not in calib:
        raise DatasetError(f"malformed calibration file {path}: missing key {key!r}", path)
    v = calib[key]
    if not isinstance(v, np.ndarray) or v.size != size:
        got = v.size if isinstance(v, np.ndarray) else repr(v)
        raise DatasetError(f"malformed calibration file {path}: {key!r} must have {size} numbers, got {got}", path)
    if not np.all(np.isfinite(v)):
        raise _nonfinite_error(path, "calibration", v, f"{key!r}:")
    return v


def read_velodyne(path: PathLike) -> np.ndarray:
    """KITTI velodyne scan: (N,4) float32 ``x (forward), y (left), z (up), reflectance``.

    An empty file, or one whose size is not a whole number of 16-byte points (a cut-short
    download), is a :class:`DatasetError` naming the file.
    """
    try:
        size = os.path.getsize(path)
        raw = np.fromfile(os.fspath(path), dtype=np.float32)
    except FileNotFoundError:
        raise DatasetError(f"missing velodyne file {path}", path) from None
    except OSError as e:
        raise DatasetError(f"cannot read velodyne file {path}: {e}", path) from None
    if size == 0:
        raise DatasetError(f"empty velodyne file {path} (0 bytes, no points)", path)
    if size % 16:
        raise DatasetError(
            f"malformed velodyne file {path}: {size} bytes is not a multiple of 16 (4 float32 per point; "
            f"{size % 16} trailing bytes, truncated?)", path,
        )
    return raw.reshape(-1, 4)


def read_depth_png(path: PathLike, scale: float = 256.0) -> np.ndarray:
    """KITTI depth png (uint16, depth * 256; 0 = invalid) -> (H,W) float32 metres."""
    d = _decode(path, cv2.IMREAD_UNCHANGED, "depth png")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise DatasetError(f"depth png {path} must be single-channel uint16 (depth*256), got {d.dtype} {d.shape}", path)
    return d.astype(np.float32) / np.float32(scale)


def _load_npy(path: PathLike) -> np.ndarray:
    try:
        return np.load(os.fspath(path), allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"missing GT file {path}", path) from None
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"cannot read .npy file {path}: {e}", path) from None


def _check_size(arr: np.ndarray, path: PathLike, size: Sequence[int] | None, ref_hw: Sequence[int] | None):
    h, w = arr.shape
    if size is not None:
        if (h, w) != tuple(size):
            raise DatasetError(f"GT file {path} has size {h}x{w} (HxW), expected {size[0]}x{size[1]} (gt_size)", path)
    elif ref_hw is not None:
        rh, rw = ref_hw
        if abs(h / w - rh / rw) > 0.02 * (rh / rw):
            raise DatasetError(
                f"GT file {path} has size {h}x{w} (HxW), whose aspect ratio does not match the image ({rh}x{rw})", path
            )


def read_dense_npy(path: PathLike, size: Sequence[int] | None = None, ref_hw: Sequence[int] | None = None) -> np.ndarray:
    """Dense depth ``.npy`` of shape (H,W) or (1,H,W) -> (H,W) float32 (0 = invalid).

    ``size`` (H,W), if given, must match exactly; otherwise the aspect ratio must match ``ref_hw``.
    """
    d = _load_npy(path)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise DatasetError(f"dense GT file {path} must have shape (H,W) or (1,H,W), got {d.shape}", path)
    _check_size(d, path, size, ref_hw)
    if not np.issubdtype(d.dtype, np.number) or np.issubdtype(d.dtype, np.complexfloating):
        raise DatasetError(f"dense GT file {path} has dtype {d.dtype}, expected real numbers", path)
    return warn_nonfinite(d.astype(np.float32), path)


def read_sparse_npz(path: PathLike, size: Sequence[int] | None = None, ref_hw: Sequence[int] | None = None) -> np.ndarray:
    """DDAD GT: a scipy sparse matrix saved with ``scipy.sparse.save_npz`` -> dense (H,W) float32."""
    from scipy import sparse

    try:
        m = sparse.load_npz(os.fspath(path))
    except FileNotFoundError:
        raise DatasetError(f"missing GT file {path}", path) from None
    except (ValueError, OSError, KeyError, EOFError) as e:
        raise DatasetError(f"cannot read sparse .npz GT file {path}: {e}", path) from None
    d = np.asarray(m.toarray(), dtype=np.float32)
    if d.ndim != 2:
        raise DatasetError(f"sparse GT file {path} must hold a 2-D matrix, got {d.shape}", path)
    _check_size(d, path, size, ref_hw)
    return warn_nonfinite(d, path)


def read_points_npy(path: PathLike) -> np.ndarray:
    """Point-list GT (nuScenes, Waymo): ``.npy`` of shape (N,3) = (x, y, depth) in full-res pixels."""
    p = _load_npy(path)
    if p.ndim != 2 or p.shape[1] != 3:
        raise DatasetError(f"point-list GT file {path} must have shape (N,3) as (x, y, depth), got {p.shape}", path)
    p = p.astype(np.float64)
    bad = ~np.all(np.isfinite(p), axis=1)
    if bad.any():
        data_warning(f"GT file {path}: {int(bad.sum())} of {len(p)} points ({bad.mean():.2%}) have NaN/inf "
                     "coordinates or depth; they are dropped", path)
    return p


class ThreadCollector:
    """A per-thread list that code deep in a call chain appends to while a ``collect()`` block of
    the same thread is open (``active()`` is None outside one; a nested block gets its own list
    and the outer one is restored on exit). Used by the data check, as ``warnings`` and
    exceptions cannot report every problem of a parallel read."""

    def __init__(self) -> None:
        self._local = threading.local()

    def active(self) -> list | None:
        return getattr(self._local, "items", None)

    @contextlib.contextmanager
    def collect(self) -> Iterator[list]:
        prev, items = self.active(), []
        self._local.items = items
        try:
            yield items
        finally:
            self._local.items = prev


_warnings = ThreadCollector()


def data_warning(message: str, path: PathLike | None = None, stacklevel: int = 2) -> None:
    """Issue a :class:`DataWarning` about ``path``, or hand ``(path, message)`` to the collector of
    this thread (see :func:`collect_data_warnings`; the data check uses it, as ``warnings`` is
    not thread-safe)."""
    sink = _warnings.active()
    if sink is not None:
        sink.append((os.fspath(path) if path is not None else None, message))
    else:
        warnings.warn(message, DataWarning, stacklevel=stacklevel + 1)


def collect_data_warnings() -> AbstractContextManager[list]:
    """``with collect_data_warnings() as msgs:`` -- data warnings of this thread go to ``msgs``
    as ``(path or None, message)``."""
    return _warnings.collect()


def warn_nonfinite(depth: np.ndarray, path: PathLike, what: str = "GT file") -> np.ndarray:
    """``depth`` (float) with NaN / inf set to 0 (invalid); a :class:`DataWarning` names
    ``path`` and the fraction of such pixels."""
    from .gt import nonfinite_fraction

    frac = nonfinite_fraction(depth)
    if frac > 0:
        data_warning(f"{what} {path}: {frac:.2%} of the depth values are NaN or inf; they count as invalid (0)",
                     path, stacklevel=3)
        depth = np.where(np.isfinite(depth), depth, 0).astype(depth.dtype, copy=False)
    return depth


def check_test_gt(depth: np.ndarray, path: PathLike) -> np.ndarray:
    """``depth`` if it can be test GT; otherwise a :class:`DatasetError` naming ``path``: no
    valid depth at all, or values not in metres (see :func:`dcpi.data.gt.gt_problem`)."""
    from .gt import gt_problem

    why = gt_problem(depth)
    if why is not None:
        raise DatasetError(f"unusable test GT {path}: {why}", path)
    return depth


def rasterize_points(points: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,3) ``(x, y, depth)`` -> (H,W) float32 depth map, 0 = invalid, nearest depth wins.

    Uses :func:`dcpi.data.gt.points_to_depth_map` (one convention for the whole project:
    coordinates rounded to the nearest pixel centre, out-of-image and non-positive depths dropped).
    """
    from .gt import points_to_depth_map

    return points_to_depth_map(points, height, width)
