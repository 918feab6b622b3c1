"""Where a trained DepthNet's error is: the test scenes' static-region scores by GT depth band.

Every test image is scored as the synthetic protocol scores it (``dcpi.eval.evaluate_sample``:
GT in (1e-3, 80) m, sky left out, the per-image median ratio of the whole valid image, the
prediction clamped), and its static pixels are then split by GT depth (``--bands``). Per band:
its share of the static pixels, Abs Rel and δ1 over its pixels (pooled over the images, so a band
is weighted by its pixels, unlike the protocol's mean over images) and the mean of pred / GT
(below 1: too near). The last row pools every band; its Abs Rel is the pixel-weighted one, which
differs from the protocol's per-image mean.

The model is the ``baseline`` row of ``configs/ablation/`` on the data set's config (``--config``,
default ``configs/synthetic.yaml``; its data, resolution and depth range), with dotted overrides
(``--set data.init_args.data_root=...``) and the weights of a Stage A file of the staged ablation
(``stageA-<key>.pt``, or any Lightning checkpoint of such a model)::

    python benchmarks/depth_bands.py --weights data_cache/ablation/stageA-<key>.pt \\
        --set data.init_args.data_root=data_cache/synthetic-s32 data.init_args.scenes=32
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from dcpi.experiments.bands import DEFAULT_BANDS, band_stats, check_bands, table


def main(argv=None) -> int:
    from dcpi.experiments.claims import BASELINE
    from dcpi.experiments.runs import build, load_nets, net_weights
    from dcpi.experiments.staged import rows_in

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True, help="a Stage A file of the staged ablation (stageA-<key>.pt) or a .ckpt")
    ap.add_argument("--config", nargs="+", default=["configs/synthetic.yaml"],
                    help="the data set's config file(s) (default: %(default)s)")
    ap.add_argument("--rows-dir", default="configs/ablation", help=f"where the {BASELINE!r} row's config is")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="dotted overrides of the configs")
    ap.add_argument("--bands", type=float, nargs="+", default=list(DEFAULT_BANDS))
    args = ap.parse_args(argv)
    bands = tuple(args.bands)
    try:
        check_bands(bands)
    except ValueError as e:
        raise SystemExit(f"--{e}") from None
    unit = build([*args.config, rows_in(args.rows_dir)[BASELINE]], args.set)
    load_nets(unit.model, net_weights(Path(args.weights)))
    unit.datamodule.setup("test")
    unit.model.eval()
    with torch.no_grad():
        rows = band_stats(unit.model, unit.datamodule.test_dataloader(), bands)
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
