"""dcpi.flow.augment: crops, flips and colour jitter that keep the flow exact (warping the source frame by
the augmented flow still gives the augmented target frame), on an analytic pair and on the synthetic set."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dcpi.flow import augment as A
from dcpi.geometry import warp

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
