"""The staged Table V protocol (issue #14) and the from-scratch one, on config files.

A row is a config file of ``configs/ablation/`` (its switches), applied on top of the experiment's
base configs (the data set's, e.g. ``configs/synthetic.yaml``, and a family's, e.g.
``configs/ablation/family/pcg+normal.yaml``) and overrides in the CLI's dotted syntax.

* **Stage A** (per family and seed): the PCG-only ``baseline`` row trained for ``a_steps`` steps,
  a learning curve and a resumable checkpoint every ``a_every`` steps
  (:func:`dcpi.experiments.curves.train_curve`), cached under ``stageA-<key>``.
* **Stage B** (per row and seed): Stage A's DepthNet and PoseNet, then exactly ``b_steps`` steps
  with the row's switches, the CPG stream (and DPC) on from the first step (Stage A was the
  warm-up), a fresh AdamW at ``b_lr``, annealed over Stage B with ``b_anneal``. Rows with the CPG
  stream also take ``cpg_configs`` / ``cpg_overrides`` (e.g. the GT-flow oracle prior).
* **scratch**: every row from random weights with the budget its configs give.

Each unit's key is a hash of its resolved config and the data's ``meta.json``
(:mod:`dcpi.experiments.records`); each finished unit is written at once and a rerun skips it; a
budget stops between units, or at Stage A's next curve point, from where a rerun resumes.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml

from dcpi.experiments import claims as cl
from dcpi.experiments.curves import read_curve, save_row_grid, train_curve
from dcpi.experiments.diagnostics import ScheduleLog, diagnose, diagnosis_table, evaluate
from dcpi.experiments.oracles import OracleFeed, OraclePose, posenet_scale, uses_oracle
from dcpi.experiments.records import Budget, config_key, data_fingerprint, load_done, write_json
from dcpi.experiments.runs import build, is_pcg_only, key_config, load_nets, lookup, net_weights, plan_steps
from dcpi.losses import LossConfig
from dcpi.optim import OptimConfig
from dcpi.vis import write_curve


@dataclass
class StagedProtocol:
    """The staged protocol's own settings (the model's and the data's are in the configs).

    Args:
        a_steps: Stage A's optimizer steps.
        a_every: a Stage A curve point (test-scene scores and a resumable checkpoint) every this many steps.
        a_anneal: one cosine cycle of the lr over Stage A's epochs, so that it ends annealed; off: the
            warm-restart cycles of ``OptimConfig``.
        b_steps: Stage B's optimizer steps (every row the same).
        b_lr: Stage B's learning rate; None: ``OptimConfig``'s default (the paper's).
        b_anneal: Stage B's lr falls along one cosine cycle over its epochs (towards ``lr_min``).
        seeds: the seeds of Stage B.
        seeded_rows: the rows run with every seed; the others with the first seed only.
        stage_a_seed: the seed of the one Stage A that every seed's rows start from.
        stage_a_per_seed: one Stage A per seed instead (the spread then covers Stage A too).
        oracle_pose: Stage B of every row uses the GT pose at the scale Stage A's PoseNet chose (a
            diagnostic: how far the PoseNet holds the depth back).
        diagnose: diagnose the CPG stream's inputs on Stage A's weights (:func:`diagnose`).
        grids: a picture per row (:func:`dcpi.experiments.curves.save_row_grid`).
    """

    a_steps: int = 2000
    a_every: int = 100
    a_anneal: bool = False
    b_steps: int = 200
    b_lr: float | None = None
    b_anneal: bool = True
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    seeded_rows: list[str] = field(default_factory=lambda: [cl.BASELINE, cl.FULL])
    stage_a_seed: int = 0
    stage_a_per_seed: bool = False
    oracle_pose: bool = False
    diagnose: bool = False
    grids: bool = True

    def __post_init__(self) -> None:
        for name in ("a_steps", "a_every", "b_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"StagedProtocol.{name} must be >= 1, got {getattr(self, name)}")
        if not self.seeds:
            raise ValueError("StagedProtocol.seeds is empty")

    def stage_b_lr(self) -> float:
        return OptimConfig().lr if self.b_lr is None else float(self.b_lr)

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> StagedProtocol:
        """The protocol of a namespace parsed with :func:`add_protocol_arguments`'s options."""
        return cls(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(cls)})


def add_protocol_arguments(ap: argparse.ArgumentParser) -> None:
    """One option per :class:`StagedProtocol` field (``--a-steps``, ``--b-anneal/--no-b-anneal``,
    ...), its default the field's and its help the field's ``Args:`` entry: a driver restates none."""
    doc = (StagedProtocol.__doc__ or "").split("Args:", 1)[-1]
    helps = {m.group(1): " ".join(m.group(2).split())
             for m in re.finditer(r"^ {8}(\w+): (.*?)(?=^ {8}\w+: |\Z)", doc, re.M | re.S)}
    hints = typing.get_type_hints(StagedProtocol)
    for f in dataclasses.fields(StagedProtocol):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        flag, hint = "--" + f.name.replace("_", "-"), hints[f.name]
        kw: dict = {"default": default, "dest": f.name, "help": f"{helps.get(f.name, '')} (default: %(default)s)"}
        if hint is bool:
            ap.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        elif typing.get_origin(hint) is list:
            ap.add_argument(flag, nargs="+", type=typing.get_args(hint)[0], **kw)
        else:
            ap.add_argument(flag, type=next(t for t in typing.get_args(hint) or (hint,) if t is not type(None)), **kw)


@dataclass
class Experiment:
    """What the rows run on: ``configs`` (the data set's config, then a family's), ``rows``
    ({name: config file}, ``baseline`` among them), ``overrides`` (every unit), ``a_overrides``
    (Stage A only), ``cpg_configs`` / ``cpg_overrides`` (the rows with the CPG stream only),
    ``family`` (the name of the results' folder)."""

    configs: list[str]
    rows: dict[str, str]
    overrides: list[str] = field(default_factory=list)
    a_overrides: list[str] = field(default_factory=list)
    cpg_configs: list[str] = field(default_factory=list)
    cpg_overrides: list[str] = field(default_factory=list)
    family: str = "pcg"

    def __post_init__(self) -> None:
        if cl.BASELINE not in self.rows:
            raise ValueError(f"the rows must include {cl.BASELINE!r} (Stage A and every interval are against it)")

    def row_units(self, row: str, seed: int | None) -> tuple[list[str], list[str]]:
        """The configs and overrides of ``row`` with ``seed`` (None: the configs' ``seed_everything``),
        with the CPG extras for a row with the CPG stream."""
        cpg = not row_is_pcg_only(self.rows[row])
        configs = [*self.configs, self.rows[row], *(self.cpg_configs if cpg else [])]
        seeded = [] if seed is None else [f"seed_everything={seed}"]
        return configs, [*self.overrides, *(self.cpg_overrides if cpg else []), *seeded]


def rows_in(folder: str | Path) -> dict[str, str]:
    """The rows of a folder: ``{stem: path}`` of its ``*.yaml`` (``baseline`` first)."""
    paths = sorted(Path(folder).glob("*.yaml"), key=lambda p: (p.stem != cl.BASELINE, p.stem))
    if not paths:
        raise FileNotFoundError(f"no row configs (*.yaml) in {folder}")
    return {p.stem: str(p) for p in paths}


def row_is_pcg_only(path: str | Path) -> bool:
    """Whether a row's config file switches CGDC, DPC and BSCA off (a switch it leaves out takes
    ``LossConfig``'s default)."""
    doc = yaml.safe_load(Path(path).read_text()) or {}
    loss = ((doc.get("model") or {}).get("init_args") or {}).get("loss") or {}
    defaults = {f.name: f.default for f in dataclasses.fields(LossConfig)}
    return not any(bool(loss.get(k, defaults[k])) for k in ("cgdc", "dpc", "bsca"))


def data_root_of(config: dict) -> str:
    return str(lookup(config, "data.init_args.data_root"))


def prepare_pseudo_depth(config: dict) -> None:
    """Write the pseudo depth a resolved config reads (``data.init_args.pseudo_depth``; idempotent)."""
    folder = (config.get("data", {}).get("init_args") or {}).get("pseudo_depth")
    if folder:
        from dcpi.data.pseudo_depth import write_pseudo_depth

        write_pseudo_depth(data_root_of(config), folder=folder)


# ----------------------------------------------------------------------------------- Stage A
def stage_a_plan(exp: Experiment, proto: StagedProtocol, seed: int):
    configs = [*exp.configs, exp.rows[cl.BASELINE]]
    return plan_steps(configs, [*exp.overrides, *exp.a_overrides, f"seed_everything={seed}"], proto.a_steps,
                      anneal=proto.a_anneal)


def stage_a_key(plan, proto: StagedProtocol) -> str:
    root = data_root_of(plan.key_config)
    return config_key({"stage": "A", "config": plan.key_config, "every": proto.a_every, "data": data_fingerprint(root)})


def run_stage_a(exp: Experiment, proto: StagedProtocol, seed: int, cache_dir: Path, budget: Budget) -> dict:
    """Stage A of ``seed``, cached or trained (resumed where a budget stopped it). Returns its
    record ``{"key", "config", "curve", "wall_s", "weights", "complete"}``; ``complete`` is False
    when the budget stopped it (its curve so far is in ``curve``)."""
    plan = stage_a_plan(exp, proto, seed)
    key = stage_a_key(plan, proto)
    weights, rec_path = Path(cache_dir) / f"stageA-{key}.pt", Path(cache_dir) / f"stageA-{key}.json"
    rec = load_done(rec_path, key)
    if rec is not None and weights.is_file():
        print(f"[stage A {exp.family} seed {seed}] cached ({weights})", flush=True)
        return rec
    out = Path(cache_dir) / f"stageA-{key}"
    prepare_pseudo_depth(plan.key_config)
    res = train_curve(plan, out, proto.a_every, budget)
    rec = {"key": key, "config": res["config"], "curve": res["rows"], "weights": str(weights),
           "wall_s": res["rows"][-1]["wall_s"] if res["rows"] else 0.0, "complete": not res["stopped"]}
    if res["stopped"]:
        return rec
    torch.save(net_weights(out / "last.ckpt"), weights.with_suffix(".tmp"))
    os.replace(weights.with_suffix(".tmp"), weights)
    write_json(rec_path, rec)
    return rec


def stage_a_diagnosis(exp: Experiment, a_rec: dict, seed: int, path: Path) -> dict:
    """:func:`diagnose` on Stage A's weights (its validation scenes), written to ``path`` at once;
    an earlier diagnosis of the same Stage A is read back instead."""
    done = load_done(path, a_rec["key"])
    if done is not None:
        return done
    t0 = time.perf_counter()
    unit = build([*exp.configs, exp.rows[cl.BASELINE]], [*exp.overrides, *exp.a_overrides, f"seed_everything={seed}"])
    load_nets(unit.model, net_weights(a_rec["weights"]))
    unit.datamodule.prepare_data()
    unit.datamodule.setup("fit")
    diag = diagnose(unit.datamodule.val_dataloader(), unit.model)
    done = {"key": a_rec["key"], "diagnosis": diag, "table": diagnosis_table(diag), "wall_s": time.perf_counter() - t0}
    write_json(path, done)
    print(f"[stage A {exp.family} seed {seed}] diagnosis ({done['wall_s']:.0f}s):\n{done['table']}", flush=True)
    return done


# ----------------------------------------------------------------------------------- Stage B
def row_plan(exp: Experiment, proto: StagedProtocol, row: str, seed: int):
    configs, overrides = exp.row_units(row, seed)
    stage_b = [f"model.init_args.optim.lr={proto.stage_b_lr()}", "model.init_args.schedule.cpg_warmup_epochs=0",
               "model.init_args.schedule.dpc_start_epoch=0"]
    return plan_steps(configs, [*overrides, *stage_b], proto.b_steps, anneal=proto.b_anneal)


def row_key(plan, a_key: str, proto: StagedProtocol) -> str:
    return config_key({"stage": "B", "stage_a": a_key, "config": plan.key_config, "oracle_pose": proto.oracle_pose,
                       "data": data_fingerprint(data_root_of(plan.key_config))})


def run_row(plan, key: str, a_rec: dict, proto: StagedProtocol, grid: Path | None = None) -> dict:
    """Stage B of one planned row: Stage A's weights, then exactly ``b_steps`` steps."""
    t0 = time.perf_counter()
    prepare_pseudo_depth(plan.key_config)
    unit = plan.build()
    load_nets(unit.model, net_weights(a_rec["weights"]))
    dm = unit.datamodule
    dm.prepare_data()
    dm.setup("fit")
    dm.setup("test")
    scale = None
    if proto.oracle_pose:  # the GT pose at the scale Stage A's PoseNet chose
        scale = posenet_scale(unit.model.pose_net, dm.val_dataloader())
        unit.model.pose_net = OraclePose(scale)
    log = ScheduleLog()
    unit.trainer.callbacks.extend([log, OracleFeed()] if uses_oracle(unit.model) else [log])
    unit.trainer.fit(unit.model, datamodule=dm)
    if unit.trainer.global_step != proto.b_steps:
        raise RuntimeError(f"Stage B ran {unit.trainer.global_step} steps, not b_steps {proto.b_steps}")
    res = evaluate(unit.model, dm.test_dataloader(), per_image=True)
    out = {"key": key, "stage_a": a_rec["key"], "config": plan.key_config, "regions": res["regions"],
           "per_image": res["per_image"], "schedule": log.epochs, "wall_s": time.perf_counter() - t0,
           "grid": str(save_row_grid(unit.model, dm.val_dataloader(), grid)) if grid is not None else None}
    if scale is not None:
        out["oracle_pose_scale"] = scale
    return out


def run_family(exp: Experiment, proto: StagedProtocol, cache_dir: Path, results_dir: Path,
               budget: Budget) -> dict:
    """Every Stage A and row of one family: ``{"stage_a": {seed: rec}, "rows": {row: {seed: rec}},
    "claims", "table", "wall_s", "complete", "stopped_before"}``. Rows are written to
    ``results_dir/<family>/<row>-seed<s>.json`` at once (Stage A's record and curve beside them)."""
    fam_dir = Path(results_dir) / exp.family
    fam: dict = {"stage_a": {}, "rows": {}, "stage_a_diagnosis": {}, "complete": True, "stopped_before": None}

    def stop(what: str) -> dict:
        fam["complete"], fam["stopped_before"] = False, what
        return fam

    for seed in proto.seeds:
        a_seed = seed if proto.stage_a_per_seed else proto.stage_a_seed
        for row in exp.rows:
            if seed != proto.seeds[0] and row not in proto.seeded_rows:
                continue
            if a_seed not in fam["stage_a"]:
                if budget.exhausted():
                    return _finish(stop(f"{exp.family} / stage A / seed {a_seed}"), proto, fam_dir)
                a_rec = run_stage_a(exp, proto, a_seed, cache_dir, budget)
                fam["stage_a"][a_seed] = a_rec
                if not a_rec["complete"]:
                    return _finish(stop(f"{exp.family} / stage A / seed {a_seed}"), proto, fam_dir)
                if proto.diagnose:
                    diag = stage_a_diagnosis(exp, a_rec, a_seed, fam_dir / f"stageA-diagnosis-seed{a_seed}.json")
                    fam["stage_a_diagnosis"][a_seed] = diag
            a_rec = fam["stage_a"][a_seed]
            plan = row_plan(exp, proto, row, seed)
            key = row_key(plan, a_rec["key"], proto)
            path = fam_dir / f"{row}-seed{seed}.json"
            done = load_done(path, key)
            if done is None:
                if budget.exhausted():
                    return _finish(stop(f"{exp.family} / {row} / seed {seed}"), proto, fam_dir)
                done = run_row(plan, key, a_rec, proto, fam_dir / f"{row}-seed{seed}.png" if proto.grids else None)
                write_json(path, done)  # at once: a rerun skips it
                print(f"[{exp.family} {row} seed {seed}] {done['wall_s']:.0f}s static Abs Rel "
                      f"{done['regions']['static']['abs_rel']:.4f}", flush=True)
            else:
                print(f"[{exp.family} {row} seed {seed}] done earlier ({path})", flush=True)
            fam["rows"].setdefault(row, {})[seed] = done
    return _finish(fam, proto, fam_dir)


def _finish(fam: dict, proto: StagedProtocol, fam_dir: Path) -> dict:
    for seed, rec in fam["stage_a"].items():
        write_json(fam_dir / f"stageA-seed{seed}.json", {k: v for k, v in rec.items() if k != "weights"})
        write_curve(rec["curve"], fam_dir / (f"stageA-curve-seed{seed}" + ("" if rec["complete"] else "-partial")))
    a_wall = sum(float(r.get("wall_s", 0.0)) for r in fam["stage_a"].values())
    b_wall = sum(float(r["wall_s"]) for by_seed in fam["rows"].values() for r in by_seed.values())
    fam["wall_s"] = {"stage_a": a_wall, "rows": b_wall, "total": a_wall + b_wall}
    fam["claims"] = cl.claims(fam["rows"], proto.seeds)
    fam["table"] = cl.rows_table(fam_dir.name, fam["rows"], proto.seeds) + "\n" + cl.claims_lines(fam["claims"])
    return fam


# ----------------------------------------------------------------------------------- scratch
def run_scratch(exp: Experiment, seed: int | None, results_dir: Path, budget: Budget) -> dict:
    """Every row from random weights, trained as ``dcpi fit`` would train it (the configs' own
    budget; ``seed`` None: their ``seed_everything``), then scored: ``{"rows": {row: {seed: rec}},
    "claims", "table", "complete"}``."""
    rows: dict = {}
    complete = True
    seeds: list[int] = []
    for row in exp.rows:
        configs, overrides = exp.row_units(row, seed)
        unit = build(configs, overrides)
        cfg = key_config(unit.config)
        row_seed = int(cfg["seed_everything"])
        seeds = seeds or [row_seed]
        key = config_key({"stage": "scratch", "config": cfg, "data": data_fingerprint(data_root_of(cfg))})
        path = Path(results_dir) / f"{row}-seed{row_seed}.json"
        rec = load_done(path, key)
        if rec is None:
            if budget.exhausted():
                complete = False
                print(f"[{row}] not run: the budget is spent; rerun to go on", flush=True)
                continue
            t0 = time.perf_counter()
            prepare_pseudo_depth(cfg)
            log = ScheduleLog()
            unit.trainer.callbacks.extend([log, OracleFeed()] if uses_oracle(unit.model) else [log])
            unit.trainer.fit(unit.model, datamodule=unit.datamodule)
            unit.datamodule.setup("test")
            res = evaluate(unit.model, unit.datamodule.test_dataloader(), per_image=True)
            rec = {"key": key, "config": cfg, **res, "schedule": log.epochs, "wall_s": time.perf_counter() - t0,
                   "pcg_only": is_pcg_only(cfg)}
            write_json(path, rec)
        print(f"[{row}] {rec['wall_s']:.0f}s  abs_rel {rec['regions']['all']['abs_rel']:.4f}", flush=True)
        rows[row] = {row_seed: rec}
    judged = cl.claims(rows, seeds)
    return {"rows": rows, "claims": judged, "complete": complete,
            "table": cl.rows_table("scratch", rows, seeds) + "\n" + cl.claims_lines(judged)}


def stage_a_curve(cache_dir: Path, key: str) -> list[dict]:
    """Stage A's curve so far (also of a Stage A a budget stopped)."""
    return read_curve(Path(cache_dir) / f"stageA-{key}")
