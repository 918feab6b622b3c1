"""dcpi.flow.formats: the KITTI 16-bit png and Middlebury .flo flow files, against files encoded by hand."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from dcpi.data.io import DatasetError
from dcpi.flow.formats import read_flo, read_flow, read_kitti_flow, write_flo, write_kitti_flow


def _flo_bytes(w: int, h: int, uv: list[tuple[float, float]]) -> bytes:
    """A .flo file encoded by hand: magic, width, height, then u, v per pixel, row by row."""
    out = struct.pack("<f", 202021.25) + struct.pack("<ii", w, h)
    for u, v in uv:
        out += struct.pack("<ff", u, v)
    return out


def test_read_flo_decodes_a_hand_encoded_file(tmp_path):
    # 3 wide, 2 high; pixel (row r, col c) holds u = c + 0.5, v = -r - 0.25
    uv = [(c + 0.5, -r - 0.25) for r in range(2) for c in range(3)]
    p = tmp_path / "a.flo"
    p.write_bytes(_flo_bytes(3, 2, uv))
    assert p.read_bytes()[:4] == b"PIEH"
    flow, valid = read_flo(p)
    assert flow.shape == (2, 2, 3) and flow.dtype == np.float32 and valid.all()
    assert flow[0].tolist() == [[0.5, 1.5, 2.5], [0.5, 1.5, 2.5]]
    assert flow[1].tolist() == [[-0.25, -0.25, -0.25], [-1.25, -1.25, -1.25]]


def test_write_flo_writes_the_same_bytes_and_round_trips(tmp_path):
    uv = [(c + 0.5, -r - 0.25) for r in range(2) for c in range(3)]
    flow = np.array([[[c + 0.5 for c in range(3)] for _ in range(2)], [[-r - 0.25] * 3 for r in range(2)]], np.float32)
    p = write_flo(tmp_path / "b.flo", flow)
    assert p.read_bytes() == _flo_bytes(3, 2, uv)
    rng = np.random.default_rng(0)
    f = rng.normal(0, 20, (2, 7, 5)).astype(np.float32)
    g, valid = read_flow(write_flo(tmp_path / "c.flo", f))
    assert np.array_equal(g, f) and valid.all()


def test_flo_unknown_values_are_invalid_and_bad_files_name_themselves(tmp_path):
    f = np.ones((2, 2, 2), np.float32)
    invalid = np.array([[True, False], [True, True]])
    g, valid = read_flo(write_flo(tmp_path / "u.flo", f, valid=invalid))
    assert valid.tolist() == invalid.tolist() and g[:, 0, 1].tolist() == [0.0, 0.0] and g[:, 1, 1].tolist() == [1.0, 1.0]
    bad = tmp_path / "bad.flo"
    bad.write_bytes(struct.pack("<f", 1.0) + struct.pack("<ii", 1, 1) + b"\0" * 8)
    with pytest.raises(DatasetError, match="magic") as e:
        read_flo(bad)
    assert str(bad) in str(e.value)
    short = tmp_path / "short.flo"
    short.write_bytes(_flo_bytes(3, 2, [(0.0, 0.0)] * 5))
    with pytest.raises(DatasetError, match="truncated"):
        read_flo(short)
    with pytest.raises(DatasetError, match="missing"):
        read_flo(tmp_path / "none.flo")


def test_read_kitti_flow_decodes_hand_made_values(tmp_path):
    # the file's channels R, G, B = u, v, valid; OpenCV writes B, G, R order
    R = np.array([[32768 + 64, 32768 - 32, 0]], np.uint16)  # u = 1, -0.5, (invalid)
    G = np.array([[32768 + 640, 32768 + 1, 0]], np.uint16)  # v = 10, 1/64
    B = np.array([[1, 1, 0]], np.uint16)
    p = tmp_path / "000000_10.png"
    assert cv2.imwrite(str(p), np.stack([B, G, R], -1))
    flow, valid = read_kitti_flow(p)
    assert valid.tolist() == [[True, True, False]]
    assert flow[0].tolist() == [[1.0, -0.5, 0.0]] and flow[1].tolist() == [[10.0, 1 / 64, 0.0]]


def test_write_kitti_flow_encodes_per_the_devkit_and_round_trips(tmp_path):
    flow = np.array([[[1.0, -0.5, 3.0]], [[10.0, 0.015625, 2.0]]], np.float32)
    valid = np.array([[True, True, False]])
    p = write_kitti_flow(tmp_path / "f.png", flow, valid)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (1, 3, 3)
    assert raw[..., 2].tolist() == [[32832, 32736, 0]] and raw[..., 1].tolist() == [[33408, 32769, 0]]
    assert raw[..., 0].tolist() == [[1, 1, 0]]
    f = np.random.default_rng(1).uniform(-300, 300, (2, 6, 9)).astype(np.float32)
    g, v = read_kitti_flow(write_kitti_flow(tmp_path / "r.png", f))
    assert v.all() and np.abs(g - f).max() <= 1 / 128 + 1e-6
    with pytest.raises(DatasetError, match="16-bit"):
        cv2.imwrite(str(tmp_path / "u8.png"), np.zeros((2, 2, 3), np.uint8))
        read_kitti_flow(tmp_path / "u8.png")
