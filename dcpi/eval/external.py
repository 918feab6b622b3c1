"""Scoring saved predictions (ours or other methods') under exactly the same protocol."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from dcpi.data.gt import gt_problem, is_point_list, nonfinite_fraction

from ..gt_file import GTFileError, read_gt_file
from .evaluate import PRED_KINDS, DepthEvaluator, check_prediction_shape, check_prediction_values
from .protocols import EvalProtocol, get_protocol


class EvalInputError(ValueError):
    """Bad prediction / GT input (wrong file, shape, count or missing key)."""


def load_predictions(pred: Any) -> np.ndarray:
    """``.npy`` path (or array) of shape (N,H,W) or (N,1,H,W) -> float32 (N,H,W)."""
    name = "predictions"
    if isinstance(pred, (str, os.PathLike)):
        name = os.fspath(pred)
        if not os.path.isfile(name):
            raise EvalInputError(f"predictions file not found: {name}")
        try:
            arr = np.load(name, allow_pickle=False)
        except Exception as e:
            raise EvalInputError(f"cannot read predictions file {name} as .npy: {e}") from e
        if isinstance(arr, np.lib.npyio.NpzFile):
            keys = list(arr.files)
            arr.close()
            raise EvalInputError(f"predictions file {name} is an .npz archive (keys {keys}); expected an .npy array")
    else:
        arr = np.asarray(pred)
    if arr.ndim == 4 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 3 or arr.shape[0] == 0:
        raise EvalInputError(f"{name} has shape {tuple(arr.shape)}; expected (N,H,W) or (N,1,H,W) with N >= 1")
    if not np.issubdtype(arr.dtype, np.number):
        raise EvalInputError(f"{name} has dtype {arr.dtype}; expected a numeric array")
    return arr.astype(np.float32, copy=False)


def _gt_entry(item: Any, i: int, source: str, protocol: EvalProtocol) -> dict[str, Any]:
    if isinstance(item, Mapping):
        if "depth_gt" not in item:
            raise EvalInputError(f"GT item {i} from {source} has no 'depth_gt' key (keys: {sorted(item)})")
        sample = {k: item[k] for k in ("depth_gt", "eval_mask", "dynamic_mask", "image", "index") if k in item}
    else:
        sample = {"depth_gt": item}
    gt = sample["depth_gt"]
    if hasattr(gt, "detach"):
        gt = gt.detach().cpu().numpy()
    gt = np.asarray(gt)
    if gt.dtype == object or not np.issubdtype(gt.dtype, np.number):
        raise EvalInputError(f"GT item {i} from {source}: depth_gt has dtype {gt.dtype}; expected numbers")
    while gt.ndim > 2 and gt.shape[0] == 1:
        gt = gt[0]
    if gt.ndim != 2:
        raise EvalInputError(f"GT item {i} from {source}: depth_gt has shape {tuple(gt.shape)}; "
                             "expected an (H,W) map or an (N,3) point list")
    if protocol.gt_resolution is None and is_point_list(gt) and gt.shape[0] > 3:
        # a 3-column depth map is implausible; point lists need the GT resolution to be rasterised
        raise EvalInputError(f"GT item {i} from {source} looks like an (N,3) point list but protocol "
                             f"{protocol.name!r} has no gt_resolution to rasterise it")
    if not is_point_list(gt, protocol.gt_resolution) or protocol.gt_resolution is None:
        why = gt_problem(gt)
        if why is not None:
            raise EvalInputError(f"GT item {i} from {source} is unusable: {why}")
        frac = nonfinite_fraction(gt)
        if frac > 0:
            warnings.warn(f"GT item {i} from {source}: {frac:.2%} of the depth values are NaN or inf; "
                          "they count as invalid", UserWarning, stacklevel=3)
    else:
        why = gt_problem(gt[:, 2])
        if why is not None:
            raise EvalInputError(f"GT item {i} from {source} (point list) is unusable: {why}")
    sample["depth_gt"] = gt
    return sample


def load_gt_source(gt_source: Any, protocol: str | EvalProtocol) -> list[dict[str, Any]]:
    """GT samples (dicts with ``depth_gt`` and optional masks) from

    * a ``.npz`` path in the layout ``export-gt`` writes, or with key ``'data'`` (Monodepth2's
      ``gt_depths.npz``: an object array of (H,W) maps, or an (N,H,W) array; entries may be (M,3)
      point lists for nuScenes/Waymo) -- read by :func:`dcpi.gt_file.read_gt_file`, which never
      runs a pickle (an object array is rebuilt only if it holds nothing but numpy arrays),
    * a ``.npy`` path holding the same array,
    * an iterable of dicts (``depth_gt`` + optional ``eval_mask``, ``dynamic_mask``) or arrays.
    """
    protocol = get_protocol(protocol)
    items: Iterable[Any]
    if isinstance(gt_source, (str, os.PathLike)):
        path = os.fspath(gt_source)
        if not os.path.isfile(path):
            raise EvalInputError(f"GT file not found: {path}")
        try:
            items = read_gt_file(path)
        except GTFileError as e:
            raise EvalInputError(str(e)) from e
        except Exception as e:
            raise EvalInputError(f"cannot read GT file {path}: {e}") from e
        source = path
    elif isinstance(gt_source, np.ndarray):
        items, source = list(gt_source), "GT array"
    else:
        try:
            items = list(gt_source)
        except TypeError:
            raise EvalInputError(f"unsupported GT source of type {type(gt_source).__name__}") from None
        source = "GT iterable"
    return [_gt_entry(item, i, source, protocol) for i, item in enumerate(items)]


def evaluate_saved_predictions(
    pred_path: Any,
    gt_source: Any,
    protocol: str | EvalProtocol = "kitti_eigen",
    kind: str = "disp",
    region_scaling: str = "shared",
    out_dir: str | None = None,
    num_vis: int = 0,
    **protocol_overrides: Any,
) -> dict[str, Any]:
    """Score a saved prediction array against GT under a protocol; returns the results dict.

    Args:
        pred_path: ``.npy`` of (N,H,W) or (N,1,H,W) disparities or depths (or the array).
        gt_source: see :func:`load_gt_source`.
        protocol: protocol or name (``protocol_overrides`` replace its fields).
        kind: ``"disp"`` or ``"depth"``.
        out_dir: if given, :func:`~dcpi.eval.report.write_reports` into it.
    """
    if kind not in PRED_KINDS:
        raise EvalInputError(f"kind must be one of {PRED_KINDS}, got {kind!r}")
    proto = get_protocol(protocol, **protocol_overrides)
    preds = load_predictions(pred_path)
    pred_name = os.fspath(pred_path) if isinstance(pred_path, (str, os.PathLike)) else "predictions array"
    gts = load_gt_source(gt_source, proto)
    gt_name = os.fspath(gt_source) if isinstance(gt_source, (str, os.PathLike)) else "GT source"
    if len(preds) != len(gts):
        raise EvalInputError(f"{pred_name} holds {len(preds)} predictions but {gt_name} holds {len(gts)} GT maps")
    ev = DepthEvaluator(proto, pred_kind=kind, num_vis=num_vis, region_scaling=region_scaling)
    for i, (p, s) in enumerate(zip(preds, gts, strict=True)):
        gt = s["depth_gt"]
        gt_hw = proto.gt_resolution if proto.gt_resolution is not None and is_point_list(gt, proto.gt_resolution) else gt.shape
        try:
            check_prediction_values(p, kind, i)
            check_prediction_shape(p.shape, gt_hw, proto, i)
            ev.add_sample(p, gt, eval_mask=s.get("eval_mask"), dynamic_mask=s.get("dynamic_mask"),
                          image=s.get("image"), index=i)
        except ValueError as e:
            msg = str(e) if str(e).startswith(f"sample {i}") else f"sample {i}: {e}"
            raise EvalInputError(f"{msg} ({pred_name} vs {gt_name})") from e
    results = ev.compute()
    if out_dir is not None:
        ev.write(out_dir, results)
    return results
