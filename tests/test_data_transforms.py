"""dcpi.data.transforms: antialiased resizing, flow resizing and the colour jitter."""
from __future__ import annotations

import numpy as np
import torch

from dcpi.data.transforms import apply_jitter, resize_flow, sample_jitter


def test_resize_is_antialiased():
    from dcpi.data.transforms import resize_image

    checker = ((np.indices((40, 120)).sum(0) % 2) * 255).astype(np.uint8)
    img = np.repeat(checker[..., None], 3, 2)
    small = resize_image(img, 17, 50)  # non-integer factor: plain bilinear would alias (up to +-96)
    assert small.shape == (17, 50, 3) and small.dtype == np.uint8
    assert np.abs(small.astype(float) - 127.5).max() <= 3
    assert resize_image(img, 40, 120) is img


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


def test_resize_flow_scales_vectors():
    f = np.stack([np.full((4, 6), 2.0), np.full((4, 6), -1.0)]).astype(np.float32)
    g = resize_flow(f, 8, 3)
    assert g.shape == (2, 8, 3) and np.allclose(g[0], 1.0) and np.allclose(g[1], -2.0)
