"""dcpi.flow.metrics: RAFT's sequence loss and the EPE / Fl metrics against hand computations."""
from __future__ import annotations

import pytest
import torch

from dcpi.flow import FlowMetrics, flow_metrics, sequence_loss


def test_sequence_loss_is_rafts_weighted_sum_over_valid_pixels():
    gt = torch.zeros(1, 2, 2, 2)
    gt[0, 0, 1, 1] = 500.0  # beyond max_flow: left out
    valid = torch.tensor([[[[True, True], [False, True]]]])  # 2 pixels count: (0,0), (0,1)
    p1 = torch.zeros(1, 2, 2, 2)
    p1[0, 0] = 1.0  # |du| = 1 on every pixel
    p2 = torch.zeros(1, 2, 2, 2)
    p2[0, 0, 0, 0], p2[0, 1, 0, 0] = 3.0, -4.0  # pixel (0,0): |du|+|dv| = 7, EPE 5; pixel (0,1): 0
    p2[0, :, 1, 0] = float("nan")  # an invalid pixel may hold anything
    # N = 2: gamma^1 * mean(1, 1) + gamma^0 * mean(7, 0)
    assert sequence_loss([p1, p2], gt, valid).item() == pytest.approx(0.8 * 1.0 + 3.5)
    assert sequence_loss([p2], gt, valid, norm="epe").item() == pytest.approx(2.5)
    assert sequence_loss([p1, p2], gt, valid, gamma=0.5, max_flow=1000.0).item() == pytest.approx(
        0.5 * (1 + 1 + 499) / 3 + (7 + 0 + 500) / 3)  # pixel (1,1) counts now: |1 - 500|, |0 - 500|
    p = torch.ones(1, 2, 2, 2, requires_grad=True)
    empty = sequence_loss([p], gt, torch.zeros_like(valid))
    empty.backward()
    assert empty.item() == 0.0 and torch.isfinite(p.grad).all()


def test_epe_and_fl_against_a_hand_computation():
    # four valid pixels: EPE 4 on |gt| 100 (not an outlier: < 5 %), EPE 4 on |gt| 10 (outlier),
    # EPE 2 on |gt| 0 (not: <= 3 px), EPE 5 on |gt| 0 (outlier); a fifth pixel is invalid
    gt = torch.zeros(1, 2, 1, 5)
    pred = torch.zeros(1, 2, 1, 5)
    gt[0, 0, 0, 0], pred[0, 0, 0, 0] = 100.0, 104.0
    gt[0, 1, 0, 1], pred[0, 1, 0, 1] = 10.0, 6.0
    pred[0, 0, 0, 2] = 2.0
    pred[0, 0, 0, 3], pred[0, 1, 0, 3] = 3.0, 4.0
    gt[0, 0, 0, 4] = float("nan")
    valid = torch.tensor([True, True, True, True, False]).view(1, 1, 1, 5)
    dynamic = torch.tensor([False, True, False, True, True]).view(1, 1, 1, 5)
    m = flow_metrics(pred, gt, valid, dynamic)
    assert m["epe_all"] == pytest.approx((4 + 4 + 2 + 5) / 4) and m["fl_all"] == pytest.approx(50.0)
    assert m["epe_static"] == pytest.approx(3.0) and m["fl_static"] == 0.0 and m["pixels_static"] == 2
    assert m["epe_dynamic"] == pytest.approx(4.5) and m["fl_dynamic"] == pytest.approx(100.0)
    none = flow_metrics(pred, gt, valid, torch.zeros_like(dynamic))
    assert none["pixels_dynamic"] == 0 and none["epe_dynamic"] == 0.0 and none["fl_dynamic"] == 0.0
    assert all(v == v for v in flow_metrics(pred, gt, torch.zeros_like(valid)).values())  # no NaN
    acc = FlowMetrics()
    acc.update(pred[..., :2], gt[..., :2], valid[..., :2], dynamic[..., :2])
    acc.update(pred[..., 2:], gt[..., 2:], valid[..., 2:], dynamic[..., 2:])
    assert acc.compute() == pytest.approx(m)  # pooled over pixels, as one batch
