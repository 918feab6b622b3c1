"""GT depth files (``gt_depths.npz``) without executing anything: the writer and the reader.

Nothing in a GT file is executed.  ``np.load`` with pickles allowed would run whatever an
object array's pickle names (a ``__reduce__`` calling ``os.system`` runs before any error), so
this module never lets numpy unpickle.

Format written by ``export-gt`` (a plain ``.npz``, no pickle; ``np.load(path)`` reads it)
    ``layout``
        a 0-d string array, ``"stacked"`` or ``"per_sample"``.
    ``layout == "stacked"`` (every depth map has the same (H,W) and every sample the same masks)
        ``data`` (N,H,W) float32 depth (0 = no GT); optional ``eval_mask`` and ``dynamic_mask``
        (N,H,W).  ``data`` is what Monodepth2's code reads as ``np.load(p)["data"]``.
    ``layout == "per_sample"`` (anything else, e.g. KITTI's Eigen split, whose images have four
    sizes)
        ``count`` (0-d int64) N, and per sample ``i = 0 .. N-1`` (``%05d``, more digits past
        99999): ``depth_00000`` ... (H_i,W_i) float32 (or an (M,3) point list), optional
        ``eval_mask_00000`` / ``dynamic_mask_00000`` of that sample.

Formats read by :func:`read_gt_file`
    * the two layouts above;
    * a file without ``layout`` whose ``data`` is a plain numeric array ((N,H,W), or (N,M,3));
    * object-array files: ``data`` an object array, as Monodepth2's ``export_gt_depth.py`` writes
      (``np.savez_compressed(p, data=np.array(maps, dtype=object))``, maps of different sizes)
      and earlier versions of ``export-gt`` did (one dict of arrays per sample).  These are
      unpickled by :class:`ArrayOnlyUnpickler`, which rebuilds numpy arrays and dtypes and refuses
      every other global (:class:`RefusedPickleError`, naming the file and the global).  Python 2
      pickles are read with ``encoding="latin1"``;
    * the same arrays as a bare ``.npy`` file.

The ``.npy`` headers are read with numpy's public :mod:`numpy.lib.format` functions.
"""
from __future__ import annotations

import os
import pickle
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["GTFileError", "RefusedPickleError", "ArrayOnlyUnpickler", "MASK_KEYS", "read_gt_file",
           "read_array", "write_gt_file"]

#: the optional per-sample arrays besides ``depth_gt``
MASK_KEYS = ("eval_mask", "dynamic_mask")

#: the globals numpy's pickle of an ndarray names (numpy 1.x and 2.x); nothing else is unpickled
_ARRAY_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
})

_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"

GTItem = np.ndarray | dict


class GTFileError(ValueError):
    """A GT file that cannot be read; the message names the file."""


class RefusedPickleError(GTFileError):
    """A pickled object array names something other than a numpy array or dtype."""


class ArrayOnlyUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays (and the builtin containers around them) and nothing else.

    ``find_class`` returns only the globals numpy's own pickles of an ndarray name
    (``numpy.core.multiarray._reconstruct`` / ``numpy._core.multiarray._reconstruct``,
    ``numpy.ndarray``, ``numpy.dtype``); any other global, and any persistent id, raises
    :class:`RefusedPickleError` naming ``source`` -- before anything is called.
    """

    def __init__(self, fp: IO[bytes], source: str, encoding: str = "latin1") -> None:
        super().__init__(fp, fix_imports=True, encoding=encoding)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ARRAY_GLOBALS:
            return super().find_class(module, name)
        raise RefusedPickleError(
            f"{self.source}: refused to unpickle the global {module}.{name}: a GT file may hold only numpy "
            "arrays (nothing in it is executed). Re-export the GT with `export-gt`, which writes no pickle."
        )

    def persistent_load(self, pid: Any) -> Any:
        raise RefusedPickleError(f"{self.source}: refused a pickled persistent id ({pid!r}); a GT file may "
                                 "hold only numpy arrays")


def _read_npy(fp: IO[bytes], source: str, encoding: str) -> np.ndarray:
    """One ``.npy`` stream: plain arrays without pickle, object arrays via :class:`ArrayOnlyUnpickler`."""
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(fp)
        else:  # 3.0: only for utf-8 field names, never an object array; numpy refuses any pickle
            fp.seek(0)
            return np.lib.format.read_array(fp, allow_pickle=False)
        if not dtype.hasobject:
            fp.seek(0)
            return np.lib.format.read_array(fp, allow_pickle=False)
    except GTFileError:
        raise
    except Exception as e:  # any reader failure: name the file
        raise GTFileError(f"cannot read {source} as .npy data ({type(e).__name__}: {e})") from e
    try:
        arr = ArrayOnlyUnpickler(fp, source, encoding=encoding).load()
    except GTFileError:
        raise
    except Exception as e:
        raise GTFileError(f"cannot unpickle the object array {source} ({type(e).__name__}: {e})") from e
    if not isinstance(arr, np.ndarray) or arr.shape != tuple(shape):
        got = f"shape {arr.shape}" if isinstance(arr, np.ndarray) else type(arr).__name__
        raise GTFileError(f"{source}: the pickled object array is {got}, its header says shape {tuple(shape)}")
    return arr


def _file_kind(path: str) -> str:
    with open(path, "rb") as f:
        head = f.read(6)
    if head[:4] in _ZIP_MAGIC:
        return "npz"
    if head == _NPY_MAGIC:
        return "npy"
    raise GTFileError(f"{path} is neither an .npz archive nor an .npy array (it starts with {head!r})")


class _Archive:
    """The ``.npy`` members of an ``.npz`` (a zip), each read by :func:`_read_npy`."""

    def __init__(self, path: str, encoding: str) -> None:
        self.path, self.encoding = path, encoding
        try:
            self.zip = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError) as e:
            raise GTFileError(f"cannot read {path} as an .npz archive ({type(e).__name__}: {e})") from e
        self.files = [n[:-4] for n in self.zip.namelist() if n.endswith(".npy")]

    def __contains__(self, key: str) -> bool:
        return key in self.files

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.files:
            raise GTFileError(f"{self.path} has no key {key!r} (keys: {self.files})")
        with self.zip.open(key + ".npy") as fp:
            return _read_npy(fp, f"{self.path} (key {key!r})", self.encoding)

    def close(self) -> None:
        self.zip.close()


def read_array(path: str | os.PathLike, key: str = "data", encoding: str = "latin1") -> np.ndarray:
    """The array ``key`` of an ``.npz`` (or the array of an ``.npy``), never running a pickle."""
    path = os.fspath(path)
    if _file_kind(path) == "npy":
        with open(path, "rb") as fp:
            return _read_npy(fp, path, encoding)
    z = _Archive(path, encoding)
    try:
        return z[key]
    finally:
        z.close()


def _scalar(z: _Archive, key: str, kind: type) -> Any:
    a = z[key]
    if a.shape != () or not isinstance(a.item(), kind):
        raise GTFileError(f"{z.path}: {key!r} must be a single {kind.__name__}, got {a.dtype} {a.shape}")
    return a.item()


def _with_masks(depth: np.ndarray, masks: Mapping[str, np.ndarray]) -> GTItem:
    return {"depth_gt": depth, **masks} if masks else depth


def read_gt_file(path: str | os.PathLike, encoding: str = "latin1") -> list[GTItem]:
    """The samples of a GT file (see the module docstring), in file order.

    Each is an array -- an (H,W) depth map or an (M,3) point list -- or, when the file holds
    masks (or an object array holds dicts), a dict with ``depth_gt`` and the masks.
    Raises :class:`GTFileError` (:class:`RefusedPickleError` for a pickle that names anything but
    numpy arrays), always naming the file; ``FileNotFoundError`` for a missing file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"GT file not found: {path}")
    if _file_kind(path) == "npy":
        return _items_of(read_array(path, encoding=encoding), path)
    z = _Archive(path, encoding)
    try:
        if "layout" not in z:
            if "data" not in z:
                raise GTFileError(f"GT file {path} has no key 'data' (keys: {z.files}); expected Monodepth2's "
                                  "gt_depths.npz layout or the layout export-gt writes")
            return _items_of(z["data"], path)
        layout = _scalar(z, "layout", str)
        if layout == "stacked":
            data = z["data"]
            if data.ndim != 3:
                raise GTFileError(f"GT file {path}: 'data' has shape {data.shape}; the stacked layout is (N,H,W)")
            masks = {k: z[k] for k in MASK_KEYS if k in z}
            for k, m in masks.items():
                if m.shape != data.shape:
                    raise GTFileError(f"GT file {path}: {k!r} has shape {m.shape}, 'data' {data.shape}")
            return [_with_masks(data[i], {k: m[i] for k, m in masks.items()}) for i in range(len(data))]
        if layout == "per_sample":
            n = _scalar(z, "count", int)
            items: list[GTItem] = []
            for i in range(n):
                depth = z[f"depth_{i:05d}"]
                items.append(_with_masks(depth, {k: z[f"{k}_{i:05d}"] for k in MASK_KEYS if f"{k}_{i:05d}" in z}))
            return items
        raise GTFileError(f"GT file {path}: unknown layout {layout!r} (expected 'stacked' or 'per_sample')")
    finally:
        z.close()


def _items_of(data: np.ndarray, path: str) -> list[GTItem]:
    if data.ndim == 0:
        raise GTFileError(f"GT file {path}: 'data' is a scalar, expected a sequence of depth maps")
    return list(data)


def _plain(value: Any, what: str) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    a = np.asarray(value)
    if a.dtype.hasobject or not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
        raise ValueError(f"{what} has dtype {a.dtype}; a GT file holds numbers or booleans only")
    return a


def write_gt_file(path: str | os.PathLike, items: Sequence[Any]) -> Path:
    """Write GT samples in the pickle-free format of the module docstring; returns the path.

    Each item is a depth map (H,W) / point list (M,3), or a mapping with ``depth_gt`` and optional
    ``eval_mask`` / ``dynamic_mask`` (arrays or tensors; a leading singleton axis is dropped).
    Depth is stored as float32, masks with their own dtype.  The ``stacked`` layout is used when
    every depth map has the same shape and every sample has the same masks, of that shape.
    ``.npz`` is appended to a path without it (as numpy does).
    """
    if len(items) == 0:
        raise ValueError("no GT samples to write")
    samples: list[dict[str, np.ndarray]] = []
    for i, item in enumerate(items):
        fields = dict(item) if isinstance(item, Mapping) else {"depth_gt": item}
        unknown = sorted(set(fields) - {"depth_gt", *MASK_KEYS})
        if "depth_gt" not in fields or unknown:
            raise ValueError(f"GT sample {i}: expected 'depth_gt' and optionally {list(MASK_KEYS)}, "
                             f"got keys {sorted(fields)}")
        s = {}
        for k, v in fields.items():
            a = _plain(v, f"GT sample {i}: {k}")
            s[k] = a[0] if a.ndim == 3 and a.shape[0] == 1 else a
        s["depth_gt"] = s["depth_gt"].astype(np.float32, copy=False)
        samples.append(s)
    first = samples[0]
    stacked = first["depth_gt"].ndim == 2 and all(
        s.keys() == first.keys() and all(v.shape == first["depth_gt"].shape for v in s.values()) for s in samples
    )
    arrays: dict[str, np.ndarray] = {}
    if stacked:
        arrays["layout"] = np.array("stacked")
        arrays["data"] = np.stack([s["depth_gt"] for s in samples])
        for k in MASK_KEYS:
            if k in first:
                arrays[k] = np.stack([s[k] for s in samples])
    else:
        arrays["layout"] = np.array("per_sample")
        arrays["count"] = np.array(len(samples), dtype=np.int64)
        for i, s in enumerate(samples):
            arrays[f"depth_{i:05d}"] = s["depth_gt"]
            for k in MASK_KEYS:
                if k in s:
                    arrays[f"{k}_{i:05d}"] = s[k]
    assert not any(a.dtype.hasobject for a in arrays.values())
    out = Path(path)
    if out.suffix != ".npz":  # np.savez_compressed appends it
        out = out.with_name(out.name + ".npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    return out
