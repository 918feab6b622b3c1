"""Flow losses and metrics: RAFT's sequence loss, EPE and KITTI's Fl outliers by region.

Shapes: flows (B,2,H,W) in pixels, masks (B,1,H,W) bool. Every mean is over the valid pixels of
its region only and is 0 (finite, with its pixel count 0) when the region is empty.

* **EPE** (end-point error) of a pixel: ``||F_pred - F_gt||_2``.
* **Fl** (KITTI 2015): the percentage of outliers, pixels whose EPE exceeds 3 px *and* 5 % of
  ``||F_gt||``. ``fl_all`` is KITTI's Fl-all; on KITTI the ``dynamic`` region is its foreground
  (``obj_map``), so ``fl_static`` / ``fl_dynamic`` are Fl-bg / Fl-fg.
* Regions: ``all`` = valid, ``static`` = valid and not dynamic, ``dynamic`` = valid and dynamic.
  The dataset means pool the pixels of every image (KITTI's Fl-all does; RAFT's EPE averages per
  image first, the same when every image has as many valid pixels).
* **Sequence loss** (RAFT, Teed & Deng 2020, eq. 7): for predictions ``f_1..f_N``,
  ``sum_i gamma^(N-i) * mean_valid |f_i - f_gt|_1`` with ``|.|_1 = |du| + |dv|``; pixels with
  ``||F_gt|| >= max_flow`` (RAFT's MAX_FLOW = 400) are left out. RAFT's code averages over both
  channels and over every pixel (invalid ones count as 0), i.e. half this value times the valid
  fraction. A single prediction (N = 1) gets the plain masked mean (``norm="l1"``) or the mean EPE
  (``norm="epe"``).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor
from torchmetrics import Metric

from dcpi._checks import POSITIVE, UNIT, check_field_types, check_ranges

__all__ = ["REGIONS", "FlowLossConfig", "endpoint_error", "outliers", "region_masks", "flow_error_sums",
           "flow_metrics", "masked_mean", "flow_loss", "sequence_loss", "FlowMetrics"]

REGIONS = ("all", "static", "dynamic")
#: KITTI's outlier thresholds: EPE > 3 px and EPE > 5 % of the GT magnitude
OUTLIER_PX = 3.0
OUTLIER_REL = 0.05


@dataclass
class FlowLossConfig:
    """The supervised flow loss (defaults: RAFT's).

    Args:
        gamma: weight decay of the earlier iterations, ``gamma^(N-i)`` for prediction i of N.
        max_flow: GT flows at least this long (pixels) are left out of the loss (not the metrics).
        norm: per-pixel error, "l1" (``|du| + |dv|``, RAFT's) or "epe" (``||d||_2``).
    """

    gamma: float = 0.8
    max_flow: float = 400.0
    norm: str = "l1"

    def __post_init__(self) -> None:
        check_field_types(self)
        check_ranges(self, {"gamma": UNIT, "max_flow": POSITIVE})
        if self.norm not in ("l1", "epe"):
            raise ValueError(f"FlowLossConfig.norm must be 'l1' or 'epe', got {self.norm!r}")


def endpoint_error(pred: Tensor, gt: Tensor) -> Tensor:
    """(B,1,H,W) ``||pred - gt||_2``."""
    return torch.linalg.vector_norm(pred.float() - gt.float(), dim=1, keepdim=True)


def outliers(epe: Tensor, gt: Tensor) -> Tensor:
    """(B,1,H,W) bool: KITTI's outliers, ``epe > 3`` and ``epe > 0.05 * ||gt||``."""
    mag = torch.linalg.vector_norm(gt.float(), dim=1, keepdim=True)
    return (epe > OUTLIER_PX) & (epe > OUTLIER_REL * mag)


def region_masks(valid: Tensor, dynamic: Tensor | None = None) -> dict[str, Tensor]:
    """``{"all", "static", "dynamic"}`` masks from the validity and the dynamic mask."""
    valid = valid.bool()
    dyn = torch.zeros_like(valid) if dynamic is None else dynamic.bool()
    return {"all": valid, "static": valid & ~dyn, "dynamic": valid & dyn}


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` over ``mask`` (0 when the mask is empty; non-finite values outside it are ignored)."""
    m = mask.expand_as(x)
    return torch.where(m, x, torch.zeros_like(x)).sum() / m.sum().clamp_min(1)


def flow_error_sums(pred: Tensor, gt: Tensor, valid: Tensor, dynamic: Tensor | None = None) -> Tensor:
    """(3 regions, 3) float64: per region of :data:`REGIONS` the EPE sum, the outlier count and the
    pixel count."""
    epe = endpoint_error(pred, gt)
    out = outliers(epe, gt)
    rows = []
    for _r, m in region_masks(valid, dynamic).items():
        e = torch.where(m, epe, torch.zeros_like(epe))  # GT of invalid pixels may be anything
        rows.append(torch.stack([e.double().sum(), (out & m).double().sum(), m.double().sum()]))
    return torch.stack(rows)


def _metrics_from_sums(sums: Tensor) -> dict[str, float]:
    res: dict[str, float] = {}
    for i, r in enumerate(REGIONS):
        n = float(sums[i, 2])
        res[f"epe_{r}"] = float(sums[i, 0]) / max(n, 1.0)
        res[f"fl_{r}"] = 100.0 * float(sums[i, 1]) / max(n, 1.0)
        res[f"pixels_{r}"] = n
    return res


def flow_metrics(pred: Tensor, gt: Tensor, valid: Tensor, dynamic: Tensor | None = None) -> dict[str, float]:
    """``epe_<region>`` (px), ``fl_<region>`` (percent outliers) and ``pixels_<region>`` for the
    batch, pooled over its pixels."""
    return _metrics_from_sums(flow_error_sums(pred, gt, valid, dynamic))


def _pixel_error(pred: Tensor, gt: Tensor, norm: str) -> Tensor:
    d = pred.float() - gt.float()
    if norm == "epe":
        return torch.linalg.vector_norm(d, dim=1, keepdim=True)
    return d.abs().sum(1, keepdim=True)


def sequence_loss(preds: Sequence[Tensor], gt: Tensor, valid: Tensor, gamma: float = 0.8,
                  max_flow: float = 400.0, norm: str = "l1") -> Tensor:
    """RAFT's sequence loss over the predictions ``preds`` (first to last; see the module docstring)."""
    if not len(preds):
        raise ValueError("sequence_loss: no predictions")
    gt = torch.where(valid.expand_as(gt), gt.float(), torch.zeros_like(gt, dtype=torch.float32))
    mask = valid.bool() & (torch.linalg.vector_norm(gt, dim=1, keepdim=True) < max_flow)
    n = len(preds)
    total = preds[0].new_zeros((), dtype=torch.float32)
    for i, p in enumerate(preds):
        total = total + gamma ** (n - 1 - i) * masked_mean(_pixel_error(p, gt, norm), mask)
    return total


def flow_loss(preds: Sequence[Tensor], gt: Tensor, valid: Tensor, cfg: FlowLossConfig) -> Tensor:
    """:func:`sequence_loss` with ``cfg``'s settings (one prediction: the masked mean error)."""
    return sequence_loss(preds, gt, valid, cfg.gamma, cfg.max_flow, cfg.norm)


class FlowMetrics(Metric):
    """The dataset's EPE / Fl / pixel counts by region, accumulated over batches (summed across
    processes under DDP); :meth:`compute` returns :func:`flow_metrics`' dict as floats."""

    full_state_update = False

    def __init__(self) -> None:
        super().__init__()
        self.add_state("sums", default=torch.zeros(len(REGIONS), 3, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, gt: Tensor, valid: Tensor, dynamic: Tensor | None = None) -> None:
        self.sums += flow_error_sums(pred, gt, valid, dynamic).to(self.sums)

    def compute(self) -> dict[str, float]:
        return _metrics_from_sums(self.sums)
