"""The staged Table V protocol (dcpi.experiments.staged, issue #14) on the tiny synthetic set:
Stage A is the PCG-only baseline row's resumable curve run, cached under a key of its resolved
config and the data's meta.json; Stage B runs every row from its weights; finished units are
skipped by a rerun, a changed config reruns exactly the units it reaches, and a budget stops
cleanly between units (or at Stage A's next curve point, from where a rerun resumes)."""
import argparse
import dataclasses
import json
from pathlib import Path

import pytest

from dcpi.experiments import staged
from dcpi.experiments.records import Budget

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "configs" / "synthetic.yaml")
ROWS = staged.rows_in(ROOT / "configs" / "ablation")
GT_FLOW = str(ROOT / "configs" / "ablation" / "prior" / "gt_flow.yaml")
NORMAL = str(ROOT / "configs" / "ablation" / "family" / "pcg+normal.yaml")


def tiny(root) -> list[str]:
    return [f"data.init_args.data_root={root}", "data.init_args.num_workers=0", "data.init_args.batch_size=2",
            "data.init_args.height=null", "data.init_args.width=null", "data.init_args.texture_contrast=null"]


def experiment(root, rows=("baseline", "full"), **kw) -> staged.Experiment:
    return staged.Experiment(configs=[SYNTHETIC], rows={r: ROWS[r] for r in rows}, overrides=tiny(root), **kw)


PROTO = dict(a_steps=2, a_every=1, b_steps=1, seeds=[0], grids=False)


class StopAfter(Budget):
    """A budget spent after ``n`` checks (the protocol checks it between units and at curve points)."""

    def __init__(self, n: int) -> None:
        super().__init__(None)
        self.left = n

    def exhausted(self) -> bool:
        self.left -= 1
        return self.left < 0


@pytest.fixture
def counted(monkeypatch):
    """Counts the Stage A trainings and the Stage B row trainings."""
    calls = {"a": 0, "row": 0}
    train_curve, run_row = staged.train_curve, staged.run_row

    def counting_curve(*a, **k):
        calls["a"] += 1
        return train_curve(*a, **k)

    def counting_row(*a, **k):
        calls["row"] += 1
        return run_row(*a, **k)

    monkeypatch.setattr(staged, "train_curve", counting_curve)
    monkeypatch.setattr(staged, "run_row", counting_row)
    return calls


def test_the_rows_are_the_config_files():
    assert list(ROWS) == ["baseline", "cgdc", "dpc", "full", "no_bsca"]
    assert {r: staged.row_is_pcg_only(p) for r, p in ROWS.items()} == {
        "baseline": True, "cgdc": False, "dpc": False, "full": False, "no_bsca": False}
    with pytest.raises(ValueError, match="baseline"):
        staged.Experiment(configs=[SYNTHETIC], rows={"full": ROWS["full"]})
    with pytest.raises(ValueError, match="a_steps"):
        staged.StagedProtocol(a_steps=0)
    with pytest.raises(FileNotFoundError, match="row configs"):
        staged.rows_in(ROOT / "tests")


def test_protocol_options_are_the_dataclass_fields():
    """A driver's options for the protocol carry the dataclass's defaults (nothing restated)."""
    ap = argparse.ArgumentParser()
    staged.add_protocol_arguments(ap)
    args = ap.parse_args([])
    assert staged.StagedProtocol.from_namespace(args) == staged.StagedProtocol()
    changed = ap.parse_args(["--a-steps", "7", "--no-b-anneal", "--seeds", "4", "5", "--b-lr", "2e-4"])
    proto = staged.StagedProtocol.from_namespace(changed)
    assert (proto.a_steps, proto.b_anneal, proto.seeds, proto.stage_b_lr()) == (7, False, [4, 5], 2e-4)
    from dcpi.optim import OptimConfig

    assert staged.StagedProtocol().stage_b_lr() == OptimConfig().lr  # None: the dataclass's default
    assert all(a.help and "default" in a.help for a in ap._actions if a.dest != "help")


def test_staged_run_resumes_caches_and_reruns_what_a_change_reaches(tiny_synthetic, tmp_path, counted, capsys):
    exp, proto = experiment(tiny_synthetic), staged.StagedProtocol(**PROTO)
    cache, rows = tmp_path / "cache", tmp_path / "rows"
    # a budget spent at Stage A's first curve point: stopped there, resumable
    fam = staged.run_family(exp, proto, cache, rows, StopAfter(1))
    assert not fam["complete"] and fam["stopped_before"] == "pcg / stage A / seed 0" and not fam["rows"]
    assert [p["step"] for p in fam["stage_a"][0]["curve"]] == [1]
    assert (rows / "pcg" / "stageA-curve-seed0-partial.csv").is_file()
    fam = staged.run_family(exp, proto, cache, rows, Budget(None))
    assert "resuming from" in capsys.readouterr().out
    assert fam["complete"] and [p["step"] for p in fam["stage_a"][0]["curve"]] == [1, 2]
    assert counted == {"a": 2, "row": 2}
    for row in ("baseline", "full"):
        rec = json.loads((rows / "pcg" / f"{row}-seed0.json").read_text())
        assert rec["stage_a"] == fam["stage_a"][0]["key"] and rec["config"]["trainer"]["max_steps"] == 1
        first = rec["schedule"][0]
        assert first["cpg_on"] and first["dpc_on"]  # Stage B: the CPG stream (and DPC) from its first step
        assert (first["cgdc"] > 0) == (row == "full")  # the baseline row's switches keep them off
        assert len(rec["per_image"]["all"]["abs_rel"]) > 0
    assert "| full | 0 | static |" in fam["table"] and "1. full beats the baseline on every metric: **" in fam["table"]
    # a rerun trains nothing
    again = staged.run_family(exp, proto, cache, rows, Budget(None))
    assert counted == {"a": 2, "row": 2} and again["rows"]["full"][0]["key"] == fam["rows"]["full"][0]["key"]
    # an override of the CPG rows reruns them only; one of every unit reruns Stage A too
    cpg = dataclasses.replace(exp, cpg_overrides=["model.init_args.loss.cgdc_outlier=3.0"])
    staged.run_family(cpg, proto, cache, rows, Budget(None))
    assert counted == {"a": 2, "row": 3}
    every = dataclasses.replace(exp, overrides=[*exp.overrides, "model.init_args.loss.ssim_alpha=0.8"])
    staged.run_family(every, proto, cache, rows, StopAfter(0))
    assert counted == {"a": 2, "row": 3}  # a spent budget starts nothing
    every = dataclasses.replace(every, rows={"baseline": ROWS["baseline"]})
    staged.run_family(every, dataclasses.replace(proto, b_steps=3), cache, rows, Budget(None))
    assert counted == {"a": 3, "row": 4}
    rec = json.loads((rows / "pcg" / "baseline-seed0.json").read_text())
    assert rec["config"]["trainer"]["max_epochs"] == 3 and len(rec["schedule"]) == 3  # b_steps over whole epochs
    assert rec["config"]["model"]["init_args"]["optim"]["lr_cycle_epochs"] == 3  # b_anneal: one cycle over them


def test_oracle_prior_oracle_pose_and_the_stage_a_diagnosis(tiny_synthetic, tmp_path, capsys):
    """The GT-flow prior as a config of the CPG rows, the GT pose at Stage A's PoseNet's scale for
    every row, and the diagnosis of Stage A's weights (the GT flow + GT pose control is exact)."""
    exp = experiment(tiny_synthetic, rows=("baseline", "cgdc"), cpg_configs=[GT_FLOW])
    proto = staged.StagedProtocol(**{**PROTO, "oracle_pose": True, "diagnose": True, "grids": True})
    fam = staged.run_family(exp, proto, tmp_path / "cache", tmp_path / "rows", Budget(None))
    assert fam["complete"]
    base, cgdc = fam["rows"]["baseline"][0], fam["rows"]["cgdc"][0]
    assert base["oracle_pose_scale"] > 0 and cgdc["oracle_pose_scale"] == base["oracle_pose_scale"]
    assert cgdc["config"]["model"]["init_args"]["flow_net"]["class_path"] == "dcpi.experiments.oracles.OracleFlow"
    assert base["config"]["model"]["init_args"]["flow_net"]["class_path"] != "dcpi.experiments.oracles.OracleFlow"
    assert Path(cgdc["grid"]).is_file()
    diag = fam["stage_a_diagnosis"][0]["diagnosis"]
    moving = [i for i, t in enumerate(diag["per_image"]["gt_pose_t_norm"]) if t > 0.01]
    assert moving and max(diag["per_image"]["dg_gt_flow_gt_pose_abs_rel_metric_median"][i] for i in moving) < 1e-3
    assert (tmp_path / "rows" / "pcg" / "stageA-diagnosis-seed0.json").is_file()
    assert "GT flow + GT pose" in capsys.readouterr().out


def test_the_normal_family_trains_the_normal_loss(tiny_synthetic, tmp_path):
    import shutil

    root = tmp_path / "set"
    shutil.copytree(tiny_synthetic, root)  # the family writes the pseudo depth beside the frames
    exp = staged.Experiment(configs=[SYNTHETIC, NORMAL], rows={"baseline": ROWS["baseline"]}, overrides=tiny(root),
                            family="pcg+normal")
    fam = staged.run_family(exp, staged.StagedProtocol(**PROTO), tmp_path / "cache", tmp_path / "rows", Budget(None))
    rec = fam["rows"]["baseline"][0]
    assert rec["config"]["model"]["init_args"]["loss"]["normal_weight"] == 0.01 and rec["schedule"][0]["normal"] > 0
    assert (tmp_path / "rows" / "pcg+normal" / "baseline-seed0.json").is_file()
