"""Ground-truth flow files: KITTI Flow 2015's 16-bit PNG and Middlebury's ``.flo`` (Sintel, FlyingChairs).

Every reader returns ``(flow, valid)``: ``flow`` float32 (2,H,W) in pixels, channel 0 = u
(column), channel 1 = v (row), the flow of the first frame to the second (``p_2 = p_1 + F(p_1)``,
the project's ``F_{t->s}`` with t = the first frame), and ``valid`` bool (H,W). Invalid pixels
hold 0 in ``flow``. Every failure is a :class:`dcpi.data.io.DatasetError` naming the file.

KITTI Flow 2015 (``flow_occ/*.png``, ``flow_noc/*.png``)
    A 3-channel uint16 PNG stored R, G, B = u, v, valid: ``u = (R - 2**15) / 64``,
    ``v = (G - 2**15) / 64`` (1/64 px steps, range about +-512 px), ``valid = B > 0``; the devkit
    writes 0 in all three channels of an invalid pixel. OpenCV reads and writes the channels in B,
    G, R order, so channel 2 of ``cv2.imread(..., IMREAD_UNCHANGED)`` is u and channel 0 the flag.
``.flo`` (Middlebury; MPI-Sintel, FlyingChairs)
    Little-endian: float32 magic 202021.25 (the bytes ``PIEH``), int32 width, int32 height, then
    ``height * width`` pairs of float32 ``(u, v)``, row by row. A component larger than 1e9 in
    magnitude marks an unknown flow (Middlebury's convention): invalid here.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import cv2
import numpy as np

from dcpi.data.gt_extras import read_flow_npy as read_dense_flow
from dcpi.data.io import DatasetError, read_png_unchanged

__all__ = ["FLO_MAGIC", "FLO_UNKNOWN", "KITTI_SCALE", "KITTI_OFFSET", "read_flo", "write_flo", "read_kitti_flow",
           "write_kitti_flow", "read_flow_npy", "read_flow"]

PathLike = Union[str, "os.PathLike[str]"]

FLO_MAGIC = 202021.25
#: a ``.flo`` component above this magnitude is an unknown flow (Middlebury)
FLO_UNKNOWN = 1e9
KITTI_SCALE = 64.0
KITTI_OFFSET = 2.0**15


def _check_flow(flow: np.ndarray, what: str) -> np.ndarray:
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[0] != 2:
        raise ValueError(f"{what}: flow must have shape (2,H,W), got {flow.shape}")
    return flow


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------- .flo
def read_flo(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """A Middlebury ``.flo`` file: ``(flow (2,H,W) float32, valid (H,W) bool)``."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"missing flow file {p}", p) from None
    except OSError as e:
        raise DatasetError(f"cannot read flow file {p}: {e}", p) from None
    if len(data) < 12:
        raise DatasetError(f"flow file {p} is {len(data)} bytes, shorter than the 12-byte .flo header", p)
    magic = float(np.frombuffer(data, "<f4", 1, 0)[0])
    if magic != FLO_MAGIC:
        raise DatasetError(f"flow file {p} is not a .flo file: its magic number is {magic!r}, not {FLO_MAGIC} "
                           "(the bytes 'PIEH')", p)
    w, h = (int(x) for x in np.frombuffer(data, "<i4", 2, 4))
    if w < 1 or h < 1 or w > 100_000 or h > 100_000:
        raise DatasetError(f"flow file {p}: bad size {w}x{h} in its header", p)
    want = 12 + 8 * w * h
    if len(data) != want:
        raise DatasetError(f"flow file {p}: {len(data)} bytes, but a {w}x{h} .flo holds {want} (truncated or "
                           "corrupt)", p)
    flow = np.frombuffer(data, "<f4", 2 * w * h, 12).reshape(h, w, 2).transpose(2, 0, 1).astype(np.float32)
    valid = np.isfinite(flow).all(0) & (np.abs(flow) < FLO_UNKNOWN).all(0)
    return np.where(valid[None], flow, 0.0).astype(np.float32), valid


def write_flo(path: PathLike, flow: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """Write ``flow`` (2,H,W) as a ``.flo`` file; pixels where ``valid`` is False are written as
    unknown (1e10, Middlebury's marker)."""
    flow = _check_flow(flow, "write_flo").astype(np.float32)
    if valid is not None:
        flow = np.where(np.asarray(valid, bool)[None], flow, np.float32(1e10))
    h, w = flow.shape[1:]
    p = Path(path)
    body = np.ascontiguousarray(flow.transpose(1, 2, 0)).astype("<f4").tobytes()
    _atomic_write(p, np.array([FLO_MAGIC], "<f4").tobytes() + np.array([w, h], "<i4").tobytes() + body)
    return p


# ------------------------------------------------------------------------------------ KITTI png
def read_kitti_flow(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI Flow 2015 16-bit PNG: ``(flow (2,H,W) float32, valid (H,W) bool)``."""
    p = Path(path)
    a = read_png_unchanged(p, "KITTI flow png")
    if a.dtype != np.uint16 or a.ndim != 3 or a.shape[2] != 3:
        raise DatasetError(f"{p} is not a KITTI flow png (3-channel 16-bit): got {a.dtype} with shape {a.shape}", p)
    valid = a[..., 0] > 0  # OpenCV's B = the file's third channel, the validity flag
    u = (a[..., 2].astype(np.float32) - KITTI_OFFSET) / KITTI_SCALE
    v = (a[..., 1].astype(np.float32) - KITTI_OFFSET) / KITTI_SCALE
    flow = np.stack([u, v]) * valid[None]
    return flow.astype(np.float32), valid


def write_kitti_flow(path: PathLike, flow: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """Write ``flow`` (2,H,W) as a KITTI Flow 2015 png (``valid`` default: every finite pixel).
    Values are rounded to 1/64 px and clipped to the format's range; invalid pixels are 0, 0, 0."""
    flow = _check_flow(flow, "write_kitti_flow").astype(np.float64)
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise ValueError(f"write_kitti_flow: {p} must end in .png")
    ok = np.isfinite(flow).all(0) if valid is None else np.asarray(valid, bool) & np.isfinite(flow).all(0)
    enc = np.clip(np.round(np.nan_to_num(flow) * KITTI_SCALE + KITTI_OFFSET), 0, 65535).astype(np.uint16)
    img = np.stack([ok.astype(np.uint16), enc[1], enc[0]], axis=-1)  # B, G, R for OpenCV = valid, v, u
    img[~ok] = 0
    tmp = p.with_name(p.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"cannot write {p}")
    os.replace(tmp, p)
    return p


# --------------------------------------------------------------------------- the synthetic set
def read_flow_npy(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The synthetic set's ``flow/%06d.npy`` (float32 (2,H,W), every pixel valid; read by the folder
    format's own reader, :func:`dcpi.data.gt_extras.read_flow_npy`)."""
    f = read_dense_flow(path)
    return f, np.ones(f.shape[1:], bool)


def read_flow(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Any of the formats above, by the file's extension (``.flo``, ``.png``, ``.npy``)."""
    ext = Path(path).suffix.lower()
    readers = {".flo": read_flo, ".png": read_kitti_flow, ".npy": read_flow_npy}
    if ext not in readers:
        raise DatasetError(f"{path}: unknown flow file type {ext!r} (known: {', '.join(readers)})", path)
    return readers[ext](path)
