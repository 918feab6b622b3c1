"""Paired comparison of two finished staged-ablation rows (their per-row JSON records).

The staged table gives each row against its own baseline. Comparing two variants of the same
row (e.g. the paper's and the release's gradient routing, ``--cpg-set``) needs the difference
between the two rows themselves, paired over the same test images::

    python benchmarks/compare_rows.py A.json B.json [--metrics abs_rel a1]
    python benchmarks/compare_rows.py A-seed0.json,A-seed1.json B-seed0.json,B-seed1.json

prints, for every region and metric, the mean of A minus B with its paired bootstrap 95%
interval over the test images (``dcpi.eval.stats.paired_bootstrap``; :mod:`dcpi.experiments.compare`). A comma-separated list
of records (one per seed) is averaged per test image first, as the staged table does for its
seeded rows; both sides must then list the same number of records. All records must score the
same test images: their ``per_image`` lists must have the same length, or it stops with the file
that differs.
"""
from __future__ import annotations

import argparse
import sys

from dcpi.experiments.compare import compare, format_table, load_rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="a row record, or several (one per seed) separated by commas")
    ap.add_argument("b", help="the same for B")
    ap.add_argument("--metrics", nargs="+", default=None, help="default: every metric of the records")
    args = ap.parse_args(argv)
    names = (str(args.a), str(args.b))
    try:
        a, b = load_rows(args.a), load_rows(args.b)
        if a.get("n_records", 1) != b.get("n_records", 1):
            raise ValueError(f"A lists {a.get('n_records', 1)} records and B {b.get('n_records', 1)}: give one per "
                             "seed on each side")
        table = format_table(compare(a, b, args.metrics, names), names)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
