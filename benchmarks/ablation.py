"""The paper's Table V ablation on config files: a thin driver of :mod:`dcpi.experiments`.

A row is a config file of ``configs/ablation/`` (``baseline``, ``cgdc``, ``dpc``, ``no_bsca``,
``full``: its CGDC / DPC / BSCA switches), applied on top of the data set's config
(``--config``, default ``configs/synthetic.yaml``) and a family's (``--families``), with overrides
in the CLI's own dotted syntax (``--set model.init_args.loss.derotation=subtract``): each unit is
built by the parser ``dcpi fit`` uses, so its defaults are those of the configs and the typed
dataclasses. Each finished unit is written at once under a key that hashes its resolved config and
the data's ``meta.json``, and a rerun skips it; ``--budget-minutes`` stops between units (or at
Stage A's next curve point, from where a rerun resumes).

``--protocol staged`` (default; issue #14, :mod:`dcpi.experiments.staged`): per family and seed,
Stage A trains the PCG-only ``baseline`` row for ``--a-steps`` (a learning curve every
``--a-every`` steps, cached under ``--cache-dir``), then Stage B runs every row from Stage A's
weights for exactly ``--b-steps`` with its own switches. The report (``--out``, and ``.md`` beside
it) holds every row, Stage A's curve, the paired-bootstrap 95% intervals of each row against the
baseline and the paper's three claims judged by them::

    python benchmarks/ablation.py --families pcg configs/ablation/family/pcg+normal.yaml --seeds 0 1 2

``--protocol scratch``: every row from random weights with the budget of its configs (that of
``dcpi fit``; change it with ``--set trainer.max_epochs=8``), seed ``seed_everything``::

    python benchmarks/ablation.py --protocol scratch --diagnose --out benchmarks/results/ablation.md

The oracle prior (the synthetic set's GT flow as the FlowNet) is a config for the CPG rows:
``--cpg-config configs/ablation/prior/gt_flow.yaml``; ``--oracle-pose`` gives Stage B the GT pose.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from dcpi.experiments import staged
from dcpi.experiments.diagnostics import diagnose, schedule_table
from dcpi.experiments.records import Budget, write_json
from dcpi.experiments.runs import build

PCG = "pcg"  # the family with no config of its own: the PCG stream of the data set's config
#: the staged report's format: an earlier report at --out in another one is replaced, not merged
REPORT_FORMAT = "dcpi.experiments.staged/1"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--protocol", choices=["staged", "scratch"], default="staged")
    ap.add_argument("--config", nargs="+", default=["configs/synthetic.yaml"],
                    help="the data set's config file(s) (default: %(default)s)")
    ap.add_argument("--families", nargs="+", default=[PCG],
                    help=f"staged: one family per item, {PCG!r} (the configs as they are) or a config file applied "
                         "after --config (e.g. configs/ablation/family/pcg+normal.yaml; its stem names it)")
    ap.add_argument("--rows-dir", default="configs/ablation", help="the row configs (*.yaml)")
    ap.add_argument("--rows", nargs="+", default=None, help="the rows to run (default: every row of --rows-dir)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="dotted overrides of every unit, e.g. data.init_args.stride=2 model.init_args.optim.lr=1e-4")
    ap.add_argument("--a-set", nargs="+", default=[], metavar="KEY=VALUE", help="dotted overrides of Stage A only")
    ap.add_argument("--cpg-config", nargs="+", default=[],
                    help="config files for the rows with the CPG stream only (e.g. configs/ablation/prior/gt_flow.yaml)")
    ap.add_argument("--cpg-set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="dotted overrides of the rows with the CPG stream only (the baseline row's record is reused)")
    staged.add_protocol_arguments(ap)
    ap.add_argument("--budget-minutes", type=float, default=None,
                    help="stop cleanly between units once this wall time is spent (a rerun goes on)")
    ap.add_argument("--cache-dir", default="data_cache/ablation", help="Stage A's weights and checkpoints (not committed)")
    ap.add_argument("--results-dir", default=None,
                    help="one JSON per finished unit (default: beside --out, <its stem>_rows/)")
    ap.add_argument("--out", default=None, help="the report (default: benchmarks/results/ablation_<protocol>.json; "
                                                "scratch: a .md, with a .json beside it)")
    return ap


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    args = parser().parse_args(argv)
    if args.out is None:
        args.out = f"benchmarks/results/ablation_{args.protocol}" + (".md" if args.protocol == "scratch" else ".json")
    if args.results_dir is None:
        args.results_dir = str(Path(args.out).with_name(Path(args.out).stem + "_rows"))
    rows = staged.rows_in(args.rows_dir)
    unknown = [r for r in args.rows or [] if r not in rows]
    if unknown:
        raise SystemExit(f"--rows: no {', '.join(unknown)} in {args.rows_dir} (rows: {', '.join(rows)})")
    args.row_files = {r: p for r, p in rows.items() if args.rows is None or r in args.rows}
    return args


def experiment(args: argparse.Namespace, family: str = PCG) -> staged.Experiment:
    extra = [] if family == PCG else [family]
    name = PCG if family == PCG else Path(family).stem
    return staged.Experiment(configs=[*args.config, *extra], rows=args.row_files, overrides=args.set,
                             a_overrides=args.a_set, cpg_configs=args.cpg_config, cpg_overrides=args.cpg_set, family=name)


def slim(fam: dict) -> dict:
    """A family's report without the per-image scores (they stay in the per-row files)."""
    out = json.loads(json.dumps(fam, default=float))
    for by_seed in out["rows"].values():
        for rec in by_seed.values():
            rec.pop("per_image", None)
    for diag in out.get("stage_a_diagnosis", {}).values():
        diag.get("diagnosis", {}).pop("per_image", None)
    return out


def main_staged(args: argparse.Namespace, argv: list[str]) -> int:
    proto, budget, t0 = staged.StagedProtocol.from_namespace(args), Budget(args.budget_minutes), time.perf_counter()
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {}
    if report and report.get("format") != REPORT_FORMAT:
        print(f"{out}: a report of another format (an earlier driver's; git keeps it) is replaced", flush=True)
        report = {}
    families = report.get("families", {})  # the families of earlier runs that this one does not touch stay
    complete = True
    for family in args.families:
        exp = experiment(args, family)
        fam = staged.run_family(exp, proto, Path(args.cache_dir), Path(args.results_dir), budget)
        fam["command"] = ["python", "benchmarks/ablation.py", *argv]
        print(fam["table"], flush=True)
        prev = families.get(exp.family)
        if fam["complete"] or prev is None or not prev.get("complete"):
            families[exp.family] = slim(fam)  # a partial table does not hide a finished one
        if not fam["complete"]:
            complete = False
            print(f"budget of {args.budget_minutes} min reached: stopped before {fam['stopped_before']}. Finished "
                  f"units are in {args.results_dir}; rerun the same command to continue.", flush=True)
            break
    report = {"format": REPORT_FORMAT, "families": families, "complete": complete,
              "wall_s_this_run": time.perf_counter() - t0}
    write_json(out, report)
    out.with_suffix(".md").write_text("\n".join(f"## {name}\n\n{fam['table']}" for name, fam in families.items()))
    return 0


def main_scratch(args: argparse.Namespace, argv: list[str]) -> int:
    exp = experiment(args)
    res = staged.run_scratch(exp, None, Path(args.results_dir), Budget(args.budget_minutes))
    if not res["complete"]:
        print(f"not finished; the finished rows are in {args.results_dir}", flush=True)
        return 0
    md = ("Synthetic ablation (Table V style) from scratch: `python benchmarks/ablation.py " + " ".join(argv) + "`.\n\n"
          "Each row, its Abs Rel against the baseline paired over the test images (95% bootstrap interval of the "
          "difference), and the paper's three claims judged on them:\n\n" + res["table"])
    diag = None
    if args.diagnose:
        unit = build([*exp.configs, exp.rows["baseline"]], exp.overrides)
        unit.datamodule.prepare_data()
        unit.datamodule.setup("fit")
        diag = diagnose(unit.datamodule.val_dataloader(), methods=("lsq", "paper"))
        md += "\nCPG input diagnostics (validation scenes, GT pose, static pixels):\n\n" + "\n".join(
            f"- {k}: {v:.4f}" for k, v in diag.items() if k not in ("per_image", "n_images")) + "\n"
    for row, by_seed in res["rows"].items():
        for rec in by_seed.values():
            md += f"\nLoss schedule, {row} (epoch means of the training losses):\n\n" + schedule_table(rec["schedule"])
    md += "\nWall time per row (s): " + ", ".join(f"{row} {rec['wall_s']:.0f}" for row, by_seed in res["rows"].items()
                                                  for rec in by_seed.values()) + "\n"
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    rows = {row: {str(s): {k: v for k, v in rec.items() if k != "per_image"} for s, rec in by_seed.items()}
            for row, by_seed in res["rows"].items()}
    write_json(out.with_suffix(".json"), {"rows": rows, "claims": res["claims"], "diagnostics": diag,
                                          "command": ["python", "benchmarks/ablation.py", *argv]})
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse(argv)
    return main_staged(args, argv) if args.protocol == "staged" else main_scratch(args, argv)


if __name__ == "__main__":
    raise SystemExit(main())
