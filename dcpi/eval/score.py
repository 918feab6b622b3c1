"""Score saved predictions from the command line.

    python -m dcpi.eval.score --pred disps.npy --gt gt_depths.npz --protocol kitti_eigen --kind disp

Prints the scaling ratios and the metrics table; ``--out-dir`` also writes metrics.json/.csv/
_latex.txt/.md. Exit status 0 on success, 2 on bad input (message names the file / field).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .external import EvalInputError, evaluate_saved_predictions
from .protocols import SCALINGS, list_protocols
from .report import format_report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dcpi.eval.score", description="Score saved depth/disparity predictions.")
    p.add_argument("--pred", required=True, help=".npy with (N,H,W) or (N,1,H,W) predictions")
    p.add_argument("--gt", required=True, help="gt_depths.npz (key 'data', Monodepth2 layout) or .npy")
    p.add_argument("--protocol", default="kitti_eigen", choices=list_protocols())
    p.add_argument("--kind", default="disp", choices=("disp", "depth"), help="what --pred holds")
    p.add_argument("--scaling", choices=SCALINGS, default=None, help="override the protocol's scaling")
    p.add_argument("--fixed-scale", type=float, default=None, help="scale factor (implies --scaling fixed)")
    p.add_argument("--min-depth", type=float, default=None)
    p.add_argument("--max-depth", type=float, default=None)
    p.add_argument("--region-scaling", choices=("shared", "per_region"), default="shared")
    p.add_argument("--out-dir", default=None, help="write metrics.json/.csv/_latex.txt/.md here")
    p.add_argument("--format", choices=("markdown", "plain"), default="markdown")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    overrides = {}
    if args.fixed_scale is not None:
        overrides["fixed_scale"] = args.fixed_scale
        overrides["scaling"] = args.scaling or "fixed"
    elif args.scaling is not None:
        overrides["scaling"] = args.scaling
    if args.min_depth is not None:
        overrides["min_depth"] = args.min_depth
    if args.max_depth is not None:
        overrides["max_depth"] = args.max_depth
    try:
        results = evaluate_saved_predictions(
            args.pred, args.gt, args.protocol, kind=args.kind, region_scaling=args.region_scaling,
            out_dir=args.out_dir, **overrides,
        )
    except (EvalInputError, RuntimeError, ValueError) as e:
        print(f"dcpi.eval.score: error: {e}", file=sys.stderr)
        return 2
    print(format_report(results, fmt=args.format))
    return 0


if __name__ == "__main__":
    sys.exit(main())
