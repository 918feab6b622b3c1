"""Per-image scoring under an :class:`~dcpi.eval.protocols.EvalProtocol` and the accumulating
:class:`DepthEvaluator` used by the LightningModule's ``test_step``.

Region-wise evaluation (paper Table III)
----------------------------------------
Every image contributes to region ``"all"`` (all valid pixels). When a sample provides a
``dynamic_mask`` it also contributes to ``"static"`` (valid and not dynamic) and, if it has at
least one valid dynamic pixel, to ``"dynamic"`` (valid and dynamic); images without valid dynamic
pixels are skipped for the dynamic region (so the region averages are over different image sets;
``num_images`` in the results says how many). By default (``region_scaling="shared"``) the median
scale is computed once per image from all valid pixels and the same scaled prediction is scored
on each region, so region errors are comparable with the full-image numbers;
``region_scaling="per_region"`` re-computes the median ratio inside each region instead.

Images with no valid GT pixel are skipped (counted in ``num_skipped``); Monodepth2 would produce
NaNs there.

Under median scaling every image is also scored for a constant prediction (one depth for every
pixel, median-scaled like the prediction, so the median GT of the image; in each region under
``per_region``): the score of a network that learned nothing, e.g. one whose disparity collapsed to
0. The results carry it as ``reference["constant"]`` and the report prints it under the table, so
that a table shows by itself whether the model learned.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from dcpi.data.gt import is_point_list, points_to_depth_map

from .metrics import METRIC_NAMES, compute_depth_metrics, to_numpy
from .protocols import EvalProtocol, crop_box, crop_mask, get_protocol

REGIONS: tuple[str, ...] = ("all", "static", "dynamic")
PRED_KINDS = ("disp", "depth")
REGION_SCALINGS = ("shared", "per_region")


@dataclass
class SampleResult:
    """Scores of one image."""

    index: int | None
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)  # region -> metric -> value
    num_pixels: dict[str, int] = field(default_factory=dict)
    ratio: float | None = None  # median-scaling ratio (region "all"), None without median scaling
    skipped: bool = False
    has_dynamic_mask: bool = False
    maps: dict[str, np.ndarray] | None = None  # for visualisation: pred_depth, gt, valid
    constant: dict[str, dict[str, float]] = field(default_factory=dict)  # a constant prediction's metrics


def _as_2d(x: Any, name: str, dtype: type[np.generic] | None = np.float64) -> np.ndarray:
    arr = to_numpy(x, dtype=dtype)
    while arr.ndim > 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D map (optionally with leading singleton dims), got shape {arr.shape}")
    return arr


def resize_prediction(pred: np.ndarray, out_hw: tuple[int, int], protocol: EvalProtocol, kind: str) -> np.ndarray:
    """Prediction (disparity or depth, any size) -> depth at ``out_hw`` (float64).

    Interpolates in ``protocol.resize_space`` (default disparity, like Monodepth2:
    ``cv2.resize(disp, (W, H))`` then ``1 / disp``) with ``protocol.resize_interp``.
    """
    if kind not in PRED_KINDS:
        raise ValueError(f"kind must be one of {PRED_KINDS}, got {kind!r}")
    pred = np.asarray(pred, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        if protocol.resize_space == "disp":
            src = pred if kind == "disp" else 1.0 / pred
        else:
            src = pred if kind == "depth" else 1.0 / pred
        h, w = int(out_hw[0]), int(out_hw[1])
        if src.shape != (h, w):
            interp = cv2.INTER_LINEAR if protocol.resize_interp == "bilinear" else cv2.INTER_NEAREST
            # float32 like Monodepth2's saved disparities; cv2 takes dsize as (W, H)
            src = cv2.resize(src.astype(np.float32), (w, h), interpolation=interp).astype(np.float64)
        return 1.0 / src if protocol.resize_space == "disp" else src


def check_prediction_values(pred: np.ndarray, kind: str, index: int | None = None) -> None:
    """A disparity / depth map must hold no NaN and no negative value (median scaling would
    flip the sign of an all-negative map and score it like a positive one)."""
    nan = int(np.count_nonzero(np.isnan(pred)))
    if nan:
        raise ValueError(f"sample {index}: the prediction has {nan} NaN value(s) of {pred.size}")
    neg = int(np.count_nonzero(pred < 0))
    if neg:
        raise ValueError(
            f"sample {index}: the prediction has {neg} negative value(s) of {pred.size} (min {float(pred.min()):.6g}); "
            f"a {kind} must be >= 0"
        )


def check_prediction_shape(pred_hw: tuple[int, int], gt_hw: tuple[int, int], protocol: EvalProtocol,
                           index: int | None = None) -> None:
    """The prediction is resized onto the GT (or onto its crop when the prediction covers the
    crop): a transposed prediction, or one whose aspect ratio differs from the GT's by more than
    ``protocol.pred_aspect_tol``, is an error naming the sample."""
    ph, pw = int(pred_hw[0]), int(pred_hw[1])
    gh, gw = int(gt_hw[0]), int(gt_hw[1])
    target = "GT"
    box = crop_box(protocol, gh, gw)  # None: the protocol has no crop
    if protocol.pred_covers_crop and box is not None:
        t, b, l, r = box
        gh, gw, target = b - t, r - l, "GT crop"
    ar_p, ar_g = pw / ph, gw / gh
    transposed = (ar_p > 1.2 and ar_g < 1 / 1.2) or (ar_p < 1 / 1.2 and ar_g > 1.2)
    tol = protocol.pred_aspect_tol
    if transposed or (tol is not None and abs(np.log(ar_p / ar_g)) > np.log1p(tol)):
        why = "transposed?" if transposed else f"more than {tol:.0%} apart"
        raise ValueError(
            f"sample {index}: prediction of {ph}x{pw} (HxW, aspect {ar_p:.3f}) for a {target} of {gh}x{gw} "
            f"(aspect {ar_g:.3f}): the aspect ratios are {why} (a prediction is only resized to the GT size)"
        )


def _maybe_rasterise(gt: np.ndarray, protocol: EvalProtocol) -> np.ndarray:
    if protocol.gt_resolution is not None and is_point_list(gt, protocol.gt_resolution):
        return points_to_depth_map(gt, *protocol.gt_resolution).astype(np.float64)
    return gt


def evaluate_sample(
    pred: Any,
    gt: Any,
    protocol: str | EvalProtocol = "kitti_eigen",
    kind: str = "disp",
    eval_mask: Any = None,
    dynamic_mask: Any = None,
    region_scaling: str = "shared",
    keep_maps: bool = False,
    index: int | None = None,
    min_valid_pixels: int = 1,
) -> SampleResult:
    """Score one prediction against one GT map.

    Args:
        pred: (h, w) disparity or depth (``kind``) at any resolution (numpy or torch).
        gt: (Hg, Wg) GT depth, 0 = invalid; or an (N, 3) point list when the protocol has a
            ``gt_resolution`` (rasterised with :func:`~dcpi.data.gt.points_to_depth_map`).
        protocol: protocol or registry name.
        eval_mask: optional (Hg, Wg) bool, False pixels are never scored (e.g. sky).
        dynamic_mask: optional (Hg, Wg) bool marking dynamic pixels (enables static/dynamic).
        region_scaling: ``"shared"`` or ``"per_region"`` (see module doc).
        keep_maps: keep the full scaled prediction / GT / valid mask for visualisation.
        min_valid_pixels: an image with fewer valid GT pixels is skipped.
    """
    protocol = get_protocol(protocol)
    if region_scaling not in REGION_SCALINGS:
        raise ValueError(f"region_scaling must be one of {REGION_SCALINGS}, got {region_scaling!r}")
    gt = _maybe_rasterise(_as_2d(gt, "depth_gt"), protocol)
    pred = _as_2d(pred, "prediction")
    masks = {}
    for name, m in (("eval_mask", eval_mask), ("dynamic_mask", dynamic_mask)):
        if m is not None:
            m = _as_2d(m, name, dtype=None).astype(bool)
            if m.shape != gt.shape:
                raise ValueError(f"{name} shape {m.shape} does not match depth_gt shape {gt.shape}")
            masks[name] = m

    hg, wg = gt.shape
    box = crop_box(protocol, hg, wg)  # None: the protocol has no crop
    if protocol.pred_covers_crop and box is not None:
        t, b, l, r = box
        gt = gt[t:b, l:r]
        masks = {k: v[t:b, l:r] for k, v in masks.items()}
        in_crop = np.ones(gt.shape, dtype=bool)
    else:
        in_crop = crop_mask(protocol, hg, wg)

    check_prediction_values(pred, kind, index)
    depth = resize_prediction(pred, gt.shape, protocol, kind)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > protocol.min_depth) & (gt < protocol.max_depth) & in_crop
    if "eval_mask" in masks:
        valid &= masks["eval_mask"]
    # before any cap or clamp, which would turn inf (a zero disparity) into max_depth
    with np.errstate(invalid="ignore"):
        bad = valid & ~(np.isfinite(depth) & (depth > 0))
    if bad.any():
        raise ValueError(
            f"sample {index}: the prediction is zero, infinite or NaN at {int(bad.sum())} of {int(valid.sum())} "
            f"valid GT pixels (after resizing to the GT): a {kind} there has no finite positive depth"
        )
    if protocol.pred_cap is not None:
        depth = np.minimum(depth, protocol.pred_cap)

    res = SampleResult(index=index, has_dynamic_mask="dynamic_mask" in masks)
    regions = {"all": valid}
    if "dynamic_mask" in masks:
        regions["static"] = valid & ~masks["dynamic_mask"]
        regions["dynamic"] = valid & masks["dynamic_mask"]
    res.num_pixels = {k: int(v.sum()) for k, v in regions.items()}
    if res.num_pixels["all"] < max(1, int(min_valid_pixels)):
        res.skipped = True
        return res

    def scale_of(m: np.ndarray) -> float:
        if protocol.scaling == "median":
            return float(np.median(gt[m]) / np.median(depth[m]))
        if protocol.scaling == "fixed":
            return float(protocol.fixed_scale)
        return 1.0

    def finish(d: np.ndarray) -> np.ndarray:
        return np.clip(d, protocol.min_depth, protocol.max_depth) if protocol.clamp_pred else d

    scale = scale_of(valid)
    if protocol.scaling == "median":
        res.ratio = scale
    scaled = finish(depth * scale)
    if not np.all(np.isfinite(scaled[valid])):
        raise ValueError(f"sample {index}: the prediction is not finite on valid GT pixels (NaN/inf or zero disparity)")
    for region, m in regions.items():
        if res.num_pixels[region] == 0:
            continue  # e.g. no dynamic pixel in this image: skipped for that region
        if region_scaling == "per_region" and protocol.scaling == "median" and region != "all":
            p = finish(depth[m] * scale_of(m))
        else:
            p = scaled[m]
        res.metrics[region] = compute_depth_metrics(gt[m], p)
        if protocol.scaling == "median":  # the constant prediction, scaled the same way
            g = gt[m] if region_scaling == "per_region" and region != "all" else gt[valid]
            res.constant[region] = compute_depth_metrics(gt[m], np.full(gt[m].shape, finish(np.median(g))))
    if keep_maps:
        res.maps = {"pred_depth": scaled.astype(np.float32), "gt": gt.astype(np.float32), "valid": valid}
    return res


def aggregate(
    records: Sequence[SampleResult],
    protocol: EvalProtocol,
    pred_kind: str = "disp",
    region_scaling: str = "shared",
) -> dict[str, Any]:
    """Average per-image results into the results dict used by :mod:`dcpi.eval.report`."""
    evaluated = [r for r in records if not r.skipped]
    if not evaluated:
        raise RuntimeError(f"no image could be evaluated ({len(records)} given, all without valid GT pixels)")
    with_dyn = any(r.has_dynamic_mask for r in evaluated)
    region_names = REGIONS if with_dyn else ("all",)
    regions, counts = {}, {}
    for region in region_names:
        rows = [r.metrics[region] for r in evaluated if region in r.metrics]
        counts[region] = len(rows)
        if rows:
            regions[region] = {k: float(np.mean([row[k] for row in rows])) for k in METRIC_NAMES}
    constant = {}
    for region in region_names:
        rows = [r.constant[region] for r in evaluated if region in r.constant]
        if rows and len(rows) == counts[region]:
            constant[region] = {k: float(np.mean([row[k] for row in rows])) for k in METRIC_NAMES}
    scaling: dict[str, Any] = {"mode": protocol.scaling}
    if protocol.scaling == "median":
        ratios = np.array([r.ratio for r in evaluated], dtype=np.float64)
        med = float(np.median(ratios))
        scaling.update(median=med, std=float(np.std(ratios / med)), count=int(ratios.size))
    elif protocol.scaling == "fixed":
        scaling["fixed_scale"] = float(protocol.fixed_scale)
    out = {
        "protocol": protocol.name,
        "protocol_config": protocol.to_dict(),
        "pred_kind": pred_kind,
        "region_scaling": region_scaling,
        "metrics": list(protocol.metrics),
        "regions": regions,
        "num_images": counts,
        "num_skipped": len(records) - len(evaluated),
        "scaling": scaling,
    }
    if constant:
        out["reference"] = {"constant": constant}
    return out


def validation_evaluator(min_depth: float, max_depth: float) -> DepthEvaluator:
    """The evaluator of validation batches: depth predictions at the GT's resolution, median
    scaling per image, GT valid in ``(min_depth, max_depth)`` (the model's depth range) and in the
    batch's ``eval_mask``, no crop, no clamp; images with fewer than 10 valid pixels are skipped
    without a warning."""
    protocol = EvalProtocol(name="validation", min_depth=min_depth, max_depth=max_depth, clamp_pred=False,
                            resize_space="depth", description="validation batches (median scaling per image)")
    return DepthEvaluator(protocol, pred_kind="depth", min_valid_pixels=10, warn_skipped=False)


def _gt_range(gt: Any, protocol: EvalProtocol) -> str:
    """Why a GT map has no valid pixel: the range of its positive finite values vs the protocol's."""
    g = to_numpy(gt, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = g[np.isfinite(g) & (g > 0)]
    keep = f"the protocol keeps depths in ({protocol.min_depth:g}, {protocol.max_depth:g}) m"
    if ok.size == 0:
        return f"the GT has no finite positive depth; {keep}"
    return f"GT depths span {ok.min():.4g}..{ok.max():.4g}; {keep} inside its crop / eval mask"


def _take(x: Any, i: int) -> Any:
    return x[i] if x is not None else None


class DepthEvaluator:
    """Accumulates per-image metrics over a test set.

    Usage from a LightningModule::

        def on_test_epoch_start(self):
            self.evaluator = DepthEvaluator("kitti_eigen", pred_kind="disp", num_vis=8)

        def test_step(self, batch, batch_idx):
            disp = self.depth_net(batch["image"])[0]          # (B,1,h,w)
            self.evaluator.update(disp, batch)

        def on_test_epoch_end(self):
            results = self.evaluator.compute()
            self.evaluator.write(self.logger.log_dir)         # metrics.json/csv/latex + grid

    Under DDP each rank sees a shard: gather ``evaluator.records`` (e.g.
    ``all_gather_object``) and :meth:`merge` them on rank 0 before :meth:`compute`.

    Args:
        protocol: protocol or registry name; ``protocol_overrides`` replace fields.
        pred_kind: ``"disp"`` (network sigmoid output after ``disp_to_depth`` scaling, or any
            disparity) or ``"depth"``.
        num_vis: keep the first ``num_vis`` samples for the qualitative grid.
        region_scaling: ``"shared"`` or ``"per_region"``.
        min_valid_pixels: images with fewer valid GT pixels are skipped.
        warn_skipped: warn once per skipped image (off for validation batches).
    """

    def __init__(
        self,
        protocol: str | EvalProtocol = "kitti_eigen",
        pred_kind: str = "disp",
        num_vis: int = 0,
        region_scaling: str = "shared",
        min_valid_pixels: int = 1,
        warn_skipped: bool = True,
        **protocol_overrides: Any,
    ) -> None:
        if pred_kind not in PRED_KINDS:
            raise ValueError(f"pred_kind must be one of {PRED_KINDS}, got {pred_kind!r}")
        if region_scaling not in REGION_SCALINGS:
            raise ValueError(f"region_scaling must be one of {REGION_SCALINGS}, got {region_scaling!r}")
        self.protocol = get_protocol(protocol, **protocol_overrides)
        self.pred_kind = pred_kind
        self.num_vis = int(num_vis)
        self.region_scaling = region_scaling
        self.min_valid_pixels = int(min_valid_pixels)
        self.warn_skipped = bool(warn_skipped)
        self.reset()

    def reset(self) -> None:
        self.records: list[SampleResult] = []
        self.vis_samples: list[dict[str, Any]] = []

    def __len__(self) -> int:
        return len(self.records)

    def add_sample(
        self,
        pred: Any,
        depth_gt: Any,
        eval_mask: Any = None,
        dynamic_mask: Any = None,
        image: Any = None,
        index: int | None = None,
    ) -> SampleResult:
        """Score one sample (pred (h,w) or (1,h,w); depth_gt (Hg,Wg) or (1,Hg,Wg))."""
        keep = len(self.vis_samples) < self.num_vis
        if index is None:
            index = len(self.records)
        res = evaluate_sample(
            pred, depth_gt, self.protocol, self.pred_kind, eval_mask=eval_mask, dynamic_mask=dynamic_mask,
            region_scaling=self.region_scaling, keep_maps=keep, index=index, min_valid_pixels=self.min_valid_pixels,
        )
        if res.skipped and self.warn_skipped:
            warnings.warn(f"sample {index}: no valid GT pixel under protocol {self.protocol.name!r} "
                          f"({_gt_range(depth_gt, self.protocol)}); skipped", stacklevel=2)
        if keep and res.maps is not None:
            vis = dict(res.maps, index=index)
            if image is not None:
                img = to_numpy(image, dtype=np.float32)
                if img.ndim == 3 and img.shape[0] in (1, 3):
                    vis["image"] = img
            self.vis_samples.append(vis)
        res.maps = None  # do not keep full maps for every image
        self.records.append(res)
        return res

    def update(self, pred: Any, batch: Mapping[str, Any]) -> list[SampleResult]:
        """Score a batch: ``pred`` (B,1,h,w) or (B,h,w); ``batch`` follows docs/batch.md.

        ``batch["depth_gt"]`` may be a (B,1,Hg,Wg) tensor or a list of per-sample maps of
        different sizes; ``eval_mask`` / ``dynamic_mask`` / ``image`` / ``index`` are optional.
        """
        if "depth_gt" not in batch:
            raise KeyError("DepthEvaluator.update: batch has no 'depth_gt' (see docs/batch.md)")
        gts = batch["depth_gt"]
        n = len(gts)
        if len(pred) != n:
            raise ValueError(f"DepthEvaluator.update: prediction batch size {len(pred)} != depth_gt batch size {n}")
        pred_np = to_numpy(pred, dtype=np.float64) if not isinstance(pred, (list, tuple)) else pred
        index = batch.get("index")
        index_np = to_numpy(index, dtype=np.int64).reshape(-1) if index is not None else None
        out = []
        for i in range(n):
            out.append(self.add_sample(
                pred_np[i], gts[i],
                eval_mask=_take(batch.get("eval_mask"), i),
                dynamic_mask=_take(batch.get("dynamic_mask"), i),
                image=_take(batch.get("image"), i),
                index=int(index_np[i]) if index_np is not None else None,
            ))
        return out

    def merge(self, records: Iterable[SampleResult]) -> None:
        """Add records computed elsewhere (e.g. other DDP ranks)."""
        self.records.extend(records)

    def dedupe(self) -> None:
        """One record per dataset index, in index order (a DistributedSampler pads the last shard
        with repeated samples; every dcpi dataset puts ``index`` in its test samples)."""
        unique: dict[int, SampleResult] = {}
        for r in self.records:
            if r.index is None:
                raise ValueError("DepthEvaluator.dedupe: a test sample without its dataset index (the batch's 'index'); "
                                 "the repeated samples of a DistributedSampler cannot be told apart")
            unique.setdefault(r.index, r)
        self.records = [unique[i] for i in sorted(unique)]

    def compute(self) -> dict[str, Any]:
        """Results dict (see :func:`aggregate`)."""
        return aggregate(self.records, self.protocol, self.pred_kind, self.region_scaling)

    def write(self, out_dir: str, results: dict[str, Any] | None = None) -> dict[str, str]:
        """:func:`~dcpi.eval.report.write_reports` plus the qualitative grid (if ``num_vis``)."""
        from .report import write_reports

        if results is None:
            results = self.compute()
        return write_reports(results, out_dir, vis_samples=self.vis_samples or None)
