"""Evaluation: metrics, per-dataset protocols, region-wise scoring, reports, external scoring.

Public API::

    compute_depth_metrics(gt, pred) -> dict                       # dcpi.eval.metrics
    EvalProtocol, get_protocol(name, **overrides), list_protocols()
    garg_crop_box(h, w), make3d_crop_box(h, w, image_hw=None)      # dcpi.eval.protocols
    evaluate_sample(pred, gt, protocol, kind, eval_mask, dynamic_mask, ...)
    DepthEvaluator(protocol, pred_kind, num_vis).update(pred, batch) / .compute() / .write(dir)
    validation_evaluator(min_depth, max_depth)                     # validation batches
    format_table(results), format_report(results), write_reports(results, out_dir)
    save_qualitative_grid(samples, path)                           # dcpi.eval.report
    evaluate_saved_predictions(pred_path, gt_source, protocol, kind)  # dcpi.eval.external
    python -m dcpi.eval.score --pred X.npy --gt gt_depths.npz --protocol kitti_eigen --kind disp

No torch import: tensors are accepted by duck typing (``.detach().cpu().numpy()``).
"""

from .evaluate import REGIONS, DepthEvaluator, SampleResult, aggregate, evaluate_sample, resize_prediction, validation_evaluator
from .external import EvalInputError, evaluate_saved_predictions, load_gt_source, load_predictions
from .metrics import METRIC_LABELS, METRIC_NAMES, compute_depth_metrics
from .protocols import (
                       DEFAULT_METRICS,
                       MAKE3D_METRICS,
                       EvalProtocol,
                       crop_box,
                       crop_mask,
                       garg_crop_box,
                       get_protocol,
                       list_protocols,
                       make3d_crop_box,
                       register_protocol,
)
from .report import format_report, format_scaling, format_table, latex_row, save_qualitative_grid, write_reports

__all__ = [
    "REGIONS", "DepthEvaluator", "SampleResult", "aggregate", "evaluate_sample", "resize_prediction",
    "validation_evaluator",
    "EvalInputError", "evaluate_saved_predictions", "load_gt_source", "load_predictions",
    "METRIC_LABELS", "METRIC_NAMES", "compute_depth_metrics",
    "DEFAULT_METRICS", "MAKE3D_METRICS", "EvalProtocol", "crop_box", "crop_mask", "garg_crop_box",
    "get_protocol", "list_protocols", "make3d_crop_box", "register_protocol",
    "format_report", "format_scaling", "format_table", "latex_row", "save_qualitative_grid", "write_reports",
]
