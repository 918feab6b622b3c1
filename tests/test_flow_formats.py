"""dcpi.flow's file formats (KITTI 16-bit png, .flo), its exact augmentation and its DataModules on
small files written in the real layouts."""
from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dcpi.data.io import DatasetError
from dcpi.flow import augment as A
from dcpi.flow.formats import read_flo, read_flow, read_kitti_flow, write_flo, write_kitti_flow
from dcpi.geometry import warp


# ------------------------------------------------------------------------------------------ .flo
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


# ---------------------------------------------------------------------------------- KITTI png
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


# ------------------------------------------------------------------------------- augmentation
H, W = 40, 56


def _texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth colour texture (bilinear sampling error under 1e-2)."""
    return np.stack([0.5 + 0.25 * np.sin(0.35 * x + 0.2 * y + k) + 0.2 * np.cos(0.15 * x - 0.3 * y + 2 * k)
                     for k in range(3)]).astype(np.float32)


def _analytic_sample() -> dict:
    """img_s = texture, F = an affine field, img_t(p) = texture(p + F(p)): warping img_s by F gives img_t."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    u = 1.7 + 0.02 * x - 0.01 * y
    v = -0.8 + 0.01 * x + 0.015 * y
    dyn = np.zeros((1, H, W), bool)
    dyn[0, 5:15, 30:50] = True
    return {"img_t": torch.from_numpy(_texture(x + u, y + v)), "img_s": torch.from_numpy(_texture(x, y)),
            "flow_gt": torch.from_numpy(np.stack([u, v]).astype(np.float32)),
            "valid": torch.ones(1, H, W, dtype=torch.bool), "dynamic": torch.from_numpy(dyn)}


def _warp_error(s: dict) -> float:
    """max |warp(img_s, flow) - img_t| over pixels whose sample point is inside img_s."""
    w, inb = warp(s["img_s"][None], s["flow_gt"][None])
    m = (inb[0] & s["valid"]).expand(3, -1, -1)
    return float((w[0] - s["img_t"]).abs()[m].max())


def test_crop_and_flips_keep_the_flow_exact():
    s = _analytic_sample()
    assert _warp_error(s) < 1e-2
    for name, out in [("crop", A.crop(s, 5, 7, 24, 32)), ("hflip", A.hflip(s)), ("vflip", A.vflip(s)),
                      ("both", A.vflip(A.hflip(A.crop(s, 3, 2, 32, 48))))]:
        assert _warp_error(out) < 1e-2, name
    assert A.hflip(s)["flow_gt"][0, 0, 0] == -s["flow_gt"][0, 0, W - 1]
    assert torch.equal(A.hflip(s)["dynamic"], torch.flip(s["dynamic"], [-1]))
    # the check can fail: a mirrored field without negating u does not warp frame 2 onto frame 1
    wrong = A.hflip(s)
    wrong["flow_gt"] = torch.flip(s["flow_gt"], [-1])
    assert _warp_error(wrong) > 0.1


def test_random_augment_with_flips_and_crop_stays_exact():
    torch.manual_seed(0)
    s = _analytic_sample()
    aug = A.FlowAugmentation(hflip_prob=0.5, vflip_prob=0.5, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)
    for _ in range(6):
        out = A.augment(s, aug, crop_size=(32, 40))
        assert out["img_t"].shape[-2:] == (32, 40) and _warp_error(out) < 1e-2
    with pytest.raises(ValueError, match="larger"):
        A.random_crop(s, (H + 1, W))


def test_color_jitter_is_photometric_only_and_shared_unless_asymmetric():
    torch.manual_seed(1)
    s = _analytic_sample()
    s["img_t"] = s["img_s"].clone()
    out = A.color_jitter(s, A.FlowAugmentation(asymmetric_prob=0.0))
    assert not torch.equal(out["img_s"], s["img_s"]) and torch.equal(out["img_t"], out["img_s"])
    for k in ("flow_gt", "valid", "dynamic"):
        assert out[k] is s[k]
    asym = A.color_jitter(s, A.FlowAugmentation(asymmetric_prob=1.0))
    assert (asym["img_t"] - asym["img_s"]).abs().max() > 1e-3
    assert float(out["img_s"].min()) >= 0.0 and float(out["img_s"].max()) <= 1.0
    with pytest.raises(ValueError, match="hue"):
        A.FlowAugmentation(hue=0.7)


def test_flip_of_the_exact_synthetic_flow_warps_frame_2_onto_frame_1(tiny_synthetic):
    """The synthetic GT flow of frame i -> i+1 warps frame i+1 onto frame i (static, non-sky pixels,
    in view); after a flip the flipped flow does the same, the warp is the mirror image, and the
    unflipped u does not."""
    from dcpi.flow.data import read_pair
    from dcpi.flow.sources import synthetic_pairs

    s = read_pair(synthetic_pairs(tiny_synthetic, ["train_000"])[1])
    assert s["flow_gt"].abs().max() > 0.5  # the pair moves

    def static_error(x: dict) -> float:
        w, inb = warp(x["img_s"][None], x["flow_gt"][None])
        m = (inb[0] & x["valid"] & ~x["dynamic"]).expand(3, -1, -1)
        return float((w[0] - x["img_t"]).abs()[m].mean())

    base = static_error(s)
    assert base < 0.03 and static_error({**s, "flow_gt": torch.zeros_like(s["flow_gt"])}) > 1.5 * base
    f = A.hflip(s)
    assert abs(static_error(f) - base) < 1e-4
    w0, _ = warp(s["img_s"][None], s["flow_gt"][None])
    w1, _ = warp(f["img_s"][None], f["flow_gt"][None])
    assert torch.allclose(w1, torch.flip(w0, [-1]), atol=1e-5)
    wrong = {**f, "flow_gt": torch.flip(s["flow_gt"], [-1])}
    assert static_error(wrong) > 1.5 * base


# -------------------------------------------------------------------------- real-format layouts
def _img(path: Path, rng, h: int, w: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


def test_kitti_datamodule_reads_its_layout(tmp_path):
    from dcpi.flow import KittiFlowDataModule

    rng = np.random.default_rng(0)
    t = tmp_path / "kitti" / "training"
    flows = {}
    for i in range(2):
        _img(t / "image_2" / f"{i:06d}_10.png", rng, 12, 20)
        _img(t / "image_2" / f"{i:06d}_11.png", rng, 12, 20)
        flows[i] = np.round(rng.uniform(-5, 5, (2, 12, 20)) * 64) / 64
        valid = rng.random((12, 20)) > 0.3
        (t / "flow_occ").mkdir(exist_ok=True)
        write_kitti_flow(t / "flow_occ" / f"{i:06d}_10.png", flows[i], valid)
        obj = np.zeros((12, 20), np.uint8)
        obj[2:5, 3:9] = 1
        (t / "obj_map").mkdir(exist_ok=True)
        cv2.imwrite(str(t / "obj_map" / f"{i:06d}_10.png"), obj)
    dm = KittiFlowDataModule(str(tmp_path / "kitti"), crop=[8, 16], num_workers=0, batch_size=1)
    dm.setup("fit")
    assert [p.name for p in dm.datasets["train"].pairs] == ["000001"] and [p.name for p in dm.datasets["val"].pairs] == ["000000"]
    b = next(iter(dm.val_dataloader()))
    f, v = read_kitti_flow(t / "flow_occ" / "000000_10.png")
    assert torch.equal(b["valid"][0, 0], torch.from_numpy(v))
    assert torch.equal(b["flow_gt"][0][:, b["valid"][0, 0]], torch.from_numpy(flows[0][:, v]).float())
    assert b["dynamic"][0, 0, 2:5, 3:9].all() and int(b["dynamic"].sum()) == 18
    rgb = cv2.imread(str(t / "image_2" / "000000_10.png"))[..., ::-1].copy()
    assert b["img_t"].shape == (1, 3, 12, 20)
    assert torch.allclose(b["img_t"][0], torch.from_numpy(rgb).permute(2, 0, 1) / 255.0)
    tb = next(iter(dm.train_dataloader()))
    assert tb["img_t"].shape == (1, 3, 8, 16) and tb["flow_gt"].shape == (1, 2, 8, 16)
    assert dm.hparams["crop"] == [8, 16] and isinstance(dm.hparams["augmentation"], dict)


def test_sintel_and_chairs_datamodules_read_their_layouts(tmp_path):
    from dcpi.flow import ChairsFlowDataModule, SintelFlowDataModule

    rng = np.random.default_rng(2)
    root = tmp_path / "sintel" / "training"
    want = {}
    for scene in ("alley_1", "cave_4"):
        for k in (1, 2, 3):
            _img(root / "clean" / scene / f"frame_{k:04d}.png", rng, 10, 14)
        for k in (1, 2):
            (root / "flow" / scene).mkdir(parents=True, exist_ok=True)
            want[(scene, k)] = rng.normal(0, 3, (2, 10, 14)).astype(np.float32)
            write_flo(root / "flow" / scene / f"frame_{k:04d}.flo", want[(scene, k)])
    dm = SintelFlowDataModule(str(tmp_path / "sintel"), val_scenes=["cave_4"], crop=None, num_workers=0, batch_size=2,
                              augmentation=A.FlowAugmentation(enabled=False))
    dm.setup("fit")
    assert [p.name for p in dm.datasets["val"].pairs] == ["cave_4/0001", "cave_4/0002"]
    b = next(iter(dm.val_dataloader()))
    assert torch.equal(b["flow_gt"][0], torch.from_numpy(want[("cave_4", 1)])) and b["valid"].all()
    assert not b["dynamic"].any()
    tb = next(iter(dm.train_dataloader()))
    assert sorted(tb["name"]) == ["alley_1/0001", "alley_1/0002"]
    with pytest.raises(DatasetError, match="not in"):
        SintelFlowDataModule(str(tmp_path / "sintel"), val_scenes=["market_6"], num_workers=0).setup("fit")

    data = tmp_path / "chairs" / "data"
    for i in range(1, 4):
        _img(data / f"{i:05d}_img1.ppm", rng, 8, 10)
        _img(data / f"{i:05d}_img2.ppm", rng, 8, 10)
        write_flo(data / f"{i:05d}_flow.flo", np.full((2, 8, 10), float(i), np.float32))
    dm = ChairsFlowDataModule(str(tmp_path / "chairs"), crop=None, num_workers=0)
    with pytest.raises(DatasetError, match="FlyingChairs_train_val.txt"):
        dm.setup("fit")
    (tmp_path / "chairs" / "FlyingChairs_train_val.txt").write_text("1\n2\n1\n")
    dm.setup("fit")
    assert [p.name for p in dm.datasets["train"].pairs] == ["00001", "00003"]
    assert float(next(iter(dm.val_dataloader()))["flow_gt"].mean()) == 2.0
