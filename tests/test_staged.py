"""The staged Table V protocol of benchmarks/ablation.py (issue #14): Stage A is the resumable
PCG-only run of benchmarks/baseline.py, cached under a key of its whole configuration; Stage B
runs every row from its weights; finished rows are skipped on a rerun and a budget stops cleanly
between units (or at Stage A's next curve point, from where a rerun resumes)."""
import importlib
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def abl(monkeypatch):
    """benchmarks/ablation.py as the module ``ablation`` (the name benchmarks/baseline.py imports,
    so both see one module)."""
    monkeypatch.syspath_prepend(str(BENCH))
    for name in ("ablation", "baseline"):
        sys.modules.pop(name, None)
    mod = importlib.import_module("ablation")
    yield mod
    for name in ("ablation", "baseline"):
        sys.modules.pop(name, None)


@pytest.fixture
def counted(abl, monkeypatch):
    """Counts the Stage A trainings (baseline.train_curve calls) and the Stage B row trainings."""
    import baseline

    calls = {"a": 0, "row": 0}
    train_curve, make_trainer = baseline.train_curve, abl._trainer

    def counting_curve(a):
        calls["a"] += 1
        return train_curve(a)

    def counting_trainer(*args, **kwargs):
        calls["row"] += 1
        return make_trainer(*args, **kwargs)

    monkeypatch.setattr(baseline, "train_curve", counting_curve)
    monkeypatch.setattr(abl, "_trainer", counting_trainer)
    return calls


def _args(root, tmp_path, *extra):
    return ["--protocol", "staged", "--data-root", str(root), "--texture-contrast", "1", "--height", "0",
            "--width", "0", "--a-steps", "2", "--a-every", "1", "--lr", "1e-4",
            "--b-steps", "1", "--batch-size", "2", "--clip", "1.0", "--pose-init-tz", "-0.05",
            "--cache-dir", str(tmp_path / "cache"), "--results-dir", str(tmp_path / "rows"),
            "--out", str(tmp_path / "staged.json"), *extra]


def test_stage_a_key_covers_every_lever(abl):
    args = type("A", (), dict(a_steps=800, a_epochs=8, a_every=None, batch_size=4, lr=1e-4, set=[], height=None,
                              width=None, clip=None, pose_init_tz=None, texture_contrast=1.0))()
    base = abl.stage_a_config(args, "pcg", 0, "fp0")
    assert abl.config_key(base) == abl.config_key(dict(reversed(list(base.items()))))  # order-free
    assert base["every"] == 100  # a_steps / a_epochs without --a-every
    keys = {abl.config_key(base)}
    for variant in (abl.stage_a_config(args, "pcg+normal", 0, "fp0"), abl.stage_a_config(args, "pcg", 1, "fp0"),
                    abl.stage_a_config(args, "pcg", 0, "fp1")):
        keys.add(abl.config_key(variant))
    for field, value in (("a_steps", 801), ("lr", 2e-4), ("batch_size", 8), ("set", ["derotation=subtract"]),
                         ("a_every", 50), ("height", 64), ("width", 224), ("clip", 1.0), ("pose_init_tz", -0.05),
                         ("texture_contrast", 3.0), ("a_anneal", True), ("stride", 2), ("train_scenes", 32)):
        other = type("A", (), {**vars(args.__class__), field: value})()
        keys.add(abl.config_key(abl.stage_a_config(other, "pcg", 0, "fp0", per_epoch=38)))
    assert len(keys) == 17  # every variant has its own key
    # stride 1 and 8 training scenes are the configuration of the runs made before --stride and
    # --train-scenes existed: the same key
    for field, value in (("stride", 1), ("train_scenes", 8)):
        unit = type("A", (), {**vars(args.__class__), field: value})()
        assert field not in base and abl.config_key(abl.stage_a_config(unit, "pcg", 0, "fp0")) == abl.config_key(base)
    # --a-anneal: one cycle over Stage A's epochs (800 steps of 38 batches: 22 epochs), the same key
    # as that value given by --set; an explicit --set value wins
    annealed = type("A", (), {**vars(args.__class__), "a_anneal": True})()
    cfg = abl.stage_a_config(annealed, "pcg", 0, "fp0", per_epoch=38)
    assert cfg["overrides"] == {"lr_cycle_epochs": 22}
    explicit = type("A", (), {**vars(args.__class__), "set": ["lr_cycle_epochs=22"]})()
    assert abl.config_key(cfg) == abl.config_key(abl.stage_a_config(explicit, "pcg", 0, "fp0"))
    both = type("A", (), {**vars(args.__class__), "a_anneal": True, "set": ["lr_cycle_epochs=5"]})()
    assert abl.stage_a_config(both, "pcg", 0, "fp0", per_epoch=38)["overrides"] == {"lr_cycle_epochs": 5}
    with pytest.raises(ValueError, match="batches per epoch"):
        abl.stage_a_config(annealed, "pcg", 0, "fp0")


def test_train_scenes_names_checks_and_generates_the_set(abl, tiny_synthetic, tmp_path, monkeypatch):
    """--train-scenes: the default root gets a -s<N> suffix (none at the default 8); a set given
    by --data-root must have that count (unchecked without the option); a default root is
    generated with it; 0 is refused."""
    import argparse

    import baseline

    ns = dict(data_root=None, family="pcg", texture_contrast=3.0)
    assert baseline.data_root(argparse.Namespace(**ns, train_scenes=None)) == Path("data_cache/synthetic-tc3")
    assert baseline.data_root(argparse.Namespace(**ns, train_scenes=8)) == Path("data_cache/synthetic-tc3")
    assert baseline.data_root(argparse.Namespace(**ns, train_scenes=32)) == Path("data_cache/synthetic-tc3-s32")
    assert baseline.data_root(argparse.Namespace(**dict(ns, texture_contrast=1.0), train_scenes=32)) == Path(
        "data_cache/synthetic-s32")
    with pytest.raises(SystemExit, match="--train-scenes must be >= 1"):
        baseline.train_scenes(argparse.Namespace(train_scenes=0))
    given = dict(ns, data_root=str(tiny_synthetic), texture_contrast=1.0)  # the tiny set has 1 training scene
    assert baseline.ensure_data(argparse.Namespace(**given, train_scenes=None)) == Path(tiny_synthetic)
    assert baseline.ensure_data(argparse.Namespace(**given, train_scenes=1)) == Path(tiny_synthetic)
    with pytest.raises(SystemExit, match="1 training scenes, not --train-scenes 32"):
        baseline.ensure_data(argparse.Namespace(**given, train_scenes=32))
    calls = []
    monkeypatch.setattr("dcpi.data.synthetic.ensure_generated", lambda root, **kw: calls.append((root, kw)))
    monkeypatch.chdir(tmp_path)
    baseline.ensure_data(argparse.Namespace(**ns, train_scenes=32))
    assert calls == [(Path("data_cache/synthetic-tc3-s32"), dict(scenes=32, workers=2, texture_contrast=3.0))]
    # recorded by a baseline.py run only when it is not the default
    rec = baseline.run_config(baseline.parse(["--out", "x", "--train-scenes", "32"]))
    assert rec["train_scenes"] == 32 and rec["data_root"] == "data_cache/synthetic-s32"
    assert "train_scenes" not in baseline.run_config(baseline.parse(["--out", "x", "--train-scenes", "8"]))


def test_oracle_rows_run_with_their_grids(abl, tiny_synthetic, tmp_path):
    """--prior gt in the staged protocol: the CPG rows train on each batch's GT flow and their grid
    triangulates the validation frames' own GT flow (a stale training batch's flow is refused)."""
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "+CGDC", "--seeds", "0", "--prior", "gt")) == 0
    rec = json.loads((tmp_path / "rows" / "pcg" / "+CGDC-seed0.json").read_text())
    assert rec["config"]["prior"] == "gt" and (tmp_path / "rows" / "pcg" / "+CGDC-seed0.png").is_file()
    oracle = abl.OracleFlow()
    oracle.flow = torch.zeros(2, 2, 8, 8)
    with pytest.raises(RuntimeError, match="no GT flow for this batch"):
        oracle(torch.zeros(3, 3, 8, 8), torch.zeros(3, 3, 8, 8))


def test_oracle_pose_rows_train_on_the_scaled_gt_pose(abl, tiny_synthetic, tmp_path, monkeypatch):
    """--pose gt: Stage B of every row (the baseline's too) takes each batch's GT pose, its
    translation at the scale Stage A's PoseNet chose (recorded), in place of the PoseNet; the
    oracle refuses a batch it was not handed; every row's key changes, and without the option
    no key does."""
    calls = []
    pose = abl.OraclePose.pose
    monkeypatch.setattr(abl.OraclePose, "pose", lambda self, *a: calls.append(a[2]) or pose(self, *a))
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "+CGDC", "--seeds", "0", "--pose", "gt")) == 0
    assert sorted(set(calls)) == [-1, 1]
    table = json.loads((tmp_path / "staged.json").read_text())["families"]["pcg"]["table"]
    assert "| +CGDC | 0 | static |" in table  # the report's table, then its claims judged
    assert "1. full beats the baseline on every metric: **not judged (a row is missing)**" in table
    assert "2. CGDC gives the largest single gain: **not judged" in table
    assert re.search(r"\+CGDC - baseline [+-]\d\.\d{4} \[", table)  # the interval that exists is given
    for row in ("baseline", "+CGDC"):
        rec = json.loads((tmp_path / "rows" / "pcg" / f"{row}-seed0.json").read_text())
        assert rec["config"]["pose"] == "gt" and rec["oracle_pose_scale"] > 0
    # the scale is the median |t| / |t_gt| of Stage A's PoseNet on the validation pairs
    from dcpi.data import SyntheticDataModule

    dm = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0)
    dm.setup("fit")
    model = abl.build(abl.ROWS["baseline"], 0, prior="none")
    abl.load_stage_a(model, next((tmp_path / "cache").glob("stageA-*.pt")))
    batch = next(iter(dm.val_dataloader()))
    ti, si = abl.pair_indices(batch)
    with torch.no_grad():
        model.pose_net.eval()
        t = model.pose_net.pose(batch["frames"][:, ti], batch["frames"][:, si], 1)[:, :3, 3].norm(dim=-1)
    want = (t / batch["pose_gt"][:, :3, 3].norm(dim=-1)).median()
    assert abl.posenet_scale(model.pose_net, dm, max_batches=1) == pytest.approx(float(want), rel=1e-6)
    assert (tmp_path / "rows" / "pcg" / "baseline-seed0.png").is_file()  # its grid used the frames' own GT pose

    oracle = abl.OraclePose(0.5)
    with pytest.raises(RuntimeError, match="no GT pose of frame -1"):
        oracle.pose(torch.zeros(2, 3, 8, 8), None, -1)
    P = torch.eye(4).repeat(2, 3, 1, 1)
    P[:, 1, :3, 3] = torch.tensor([1.0, 2.0, -4.0])
    oracle.poses, oracle.frame_ids = P, [0, -1, 1]
    T = oracle.pose(torch.zeros(2, 3, 8, 8), None, -1)
    assert torch.equal(T[:, :3, 3], torch.tensor([[0.5, 1.0, -2.0]] * 2)) and torch.equal(T[:, :3, :3], P[:, 1, :3, :3])
    assert torch.equal(P[:, 1, :3, 3], torch.tensor([[1.0, 2.0, -4.0]] * 2))  # the batch's tensor is untouched
    with pytest.raises(RuntimeError, match="no GT pose"):
        oracle.pose(torch.zeros(3, 3, 8, 8), None, 1)  # another batch's size

    args = type("A", (), dict(b_steps=200, batch_size=8, lr=3e-4, set=[], height=64, width=224, clip=1.0,
                              prior="dis", b_lr=1e-4, b_anneal=True, cpg_set=[]))()
    before = {r: abl.config_key(abl.row_config(args, "pcg", r, 0, "k")) for r in abl.ROWS}
    args.pose = "net"
    assert {r: abl.config_key(abl.row_config(args, "pcg", r, 0, "k")) for r in abl.ROWS} == before
    args.pose = "gt"
    assert all(abl.config_key(abl.row_config(args, "pcg", r, 0, "k")) != before[r] for r in abl.ROWS)


def test_set_reads_numbers_as_numbers(abl):
    """--set key=value: 1e-4 is a number (PyYAML alone reads it as a string), words stay strings,
    lists and booleans parse; an unknown key is refused."""
    got = abl._parse_set(["smoothness_weight=1e-4", "lr_cycle_epochs=53", "derotation=subtract", "automask=false",
                          'cgdc_grad=["depth", "pose_tz"]', "bsca_outlier=null", "cgdc_grad=[depth]"])
    assert got == {"smoothness_weight": 1e-4, "lr_cycle_epochs": 53, "derotation": "subtract", "automask": False,
                   "cgdc_grad": ["depth"], "bsca_outlier": None}
    assert isinstance(got["smoothness_weight"], float)
    with pytest.raises(SystemExit, match="not_an_argument"):
        abl._parse_set(["not_an_argument=1"])


def test_smoothness_weight_option_is_the_set_form(abl, tiny_synthetic, tmp_path):
    """--smoothness-weight W reaches both stages as --set smoothness_weight=W (so the keys are
    those of the --set form); an explicit --set value wins."""
    out = tmp_path / "staged.json"
    for extra, want in ((["--smoothness-weight", "1e-4"], ["smoothness_weight=0.0001"]),
                        (["--smoothness-weight", "1e-4", "--set", "smoothness_weight=0.01"], ["smoothness_weight=0.01"])):
        argv = _args(tiny_synthetic, tmp_path, "--budget-minutes", "0", *extra)
        assert abl.main(argv) == 0
        assert json.loads(out.read_text())["args"]["set"] == want
        out.unlink()


def test_stage_a_adopts_a_baseline_run_of_its_configuration(abl, counted, tiny_synthetic, tmp_path, capsys):
    """--stage-a-from: a benchmarks/baseline.py run of Stage A's exact configuration becomes Stage A
    (copied, not retrained: the rows start from its weights); one of another configuration is
    refused with the fields that differ."""
    import baseline

    def run(out, lr):
        assert baseline.main(["--data-root", str(tiny_synthetic), "--batch-size", "2", "--lr", lr, "--clip", "1.0",
                              "--pose-init-tz", "-0.05", "--steps", "2", "--every", "1", "--out", str(out)]) == 0

    run(tmp_path / "run", "1e-4")
    other = tmp_path / "other"
    run(other, "2e-4")
    with pytest.raises(SystemExit, match=r"differs from Stage A's in lr \(0\.0002 vs 0\.0001\)"):
        abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "--seeds", "0", "--no-grids",
                       "--stage-a-from", str(other)))
    capsys.readouterr()
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "--seeds", "0", "--no-grids",
                          "--stage-a-from", str(tmp_path / "run"))) == 0
    printed = capsys.readouterr().out
    assert "adopted the run" in printed and "already at step 2" in printed
    cached = torch.load(next((tmp_path / "cache").glob("stageA-*.pt")), weights_only=True)
    state = torch.load(tmp_path / "run" / "last.ckpt", weights_only=False)["state_dict"]
    for net in ("depth_net", "pose_net"):  # Stage A's weights are the adopted run's
        assert cached[net] and all(torch.equal(v, state[f"{net}.{k}"]) for k, v in cached[net].items())
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert [p["step"] for p in rep["families"]["pcg"]["stage_a"]["0"]["curve"]] == [1, 2]
    assert counted["row"] == 1


def test_cpg_set_changes_the_cpg_rows_only(abl, monkeypatch):
    """--cpg-set: the CPG rows' keys and models change; the baseline row's key does not (so its
    record is reused), nor does Stage A's; a bad key is refused before anything runs."""
    args = type("A", (), dict(b_steps=200, batch_size=8, lr=3e-4, set=[], height=64, width=224, clip=1.0,
                              prior="dis", b_lr=1e-4, b_anneal=True, cpg_set=[]))()
    plain = {r: abl.row_config(args, "pcg", r, 0, "k") for r in abl.ROWS}
    args.cpg_set = ["cgdc_grad=[depth,pose_tz]", "bsca_grad=[flow]"]
    routed = {r: abl.row_config(args, "pcg", r, 0, "k") for r in abl.ROWS}
    assert abl.config_key(routed["baseline"]) == abl.config_key(plain["baseline"])
    for r in ("+CGDC", "+DPC", "no BSCA", "full"):
        assert abl.config_key(routed[r]) != abl.config_key(plain[r])
        assert routed[r]["cpg_overrides"] == {"cgdc_grad": ["depth", "pose_tz"], "bsca_grad": ["flow"]}
    built = {}

    class Built(Exception):
        pass

    def spy_build(sw, seed, overrides, prior):  # what the row's model is built with; then stop
        built.update(overrides)
        raise Built

    monkeypatch.setattr(abl, "build", spy_build)
    dm = type("D", (), {"train_dataloader": lambda self: range(38)})()
    with pytest.raises(Built):
        abl.run_row(args, dm, "pcg", "full", 0, "k", Path("unused"))
    assert built["cgdc_grad"] == ["depth", "pose_tz"] and built["bsca_grad"] == ["flow"] and built["lr"] == 1e-4
    with pytest.raises(SystemExit, match="cgdc_gard"):
        abl.main_staged(["--cpg-set", "cgdc_gard=[depth]"])


def test_prior_changes_the_cpg_rows_keys_only(abl):
    """--prior gt: the PCG-only baseline trains without a prior either way, so its key (and
    record) is the DIS table's; every CPG row's key differs."""
    args = type("A", (), dict(b_steps=200, batch_size=8, lr=3e-4, set=[], height=64, width=224, clip=1.0,
                              prior="dis", b_lr=1e-4, b_anneal=True, cpg_set=[]))()
    dis = {r: abl.config_key(abl.row_config(args, "pcg", r, 0, "k")) for r in abl.ROWS}
    args.prior = "gt"
    gt = {r: abl.config_key(abl.row_config(args, "pcg", r, 0, "k")) for r in abl.ROWS}
    assert gt["baseline"] == dis["baseline"]
    assert all(gt[r] != dis[r] for r in abl.ROWS if r != "baseline")


def test_stage_b_lr_options_and_their_keys(abl):
    """--b-lr / --b-anneal: unset, a row's configuration (and so its record's key) is the plain one;
    set, they change the key and what the row's model is built with."""
    args = type("A", (), dict(b_steps=200, batch_size=8, lr=3e-4, set=["lr_cycle_epochs=53"],
                              height=96, width=320, clip=1.0, prior="dis", b_lr=None, b_anneal=False))()
    plain = {"stage_a": "k", "row": "full", "switches": abl.ROWS["full"], "steps": 200, "batch_size": 8,
              "lr": 3e-4, "seed": 0, "overrides": {"lr_cycle_epochs": 53}, "height": 96, "width": 320, "clip": 1.0,
              "prior": "dis",  # the routing default changed on 2026-12-20, the photometric mean on
              # 2026-12-21 (LEGACY_DEFAULTS):
              "changed_defaults": {"photometric_mean": "all", "cgdc_grad": ["depth", "pose_tz"],
                                   "dpc_grad": ["depth", "pose_tz"], "bsca_grad": ["flow"]}}
    cfg = abl.row_config(args, "pcg", "full", 0, "k")
    assert abl.config_key(cfg) == abl.config_key(plain)
    assert abl._b_overrides(cfg, 6) == {"lr": 3e-4, "cpg_warmup_epochs": 0, "dpc_start_epoch": 0}
    args.b_lr = 1e-4
    cfg_lr = abl.row_config(args, "pcg", "full", 0, "k")
    assert cfg_lr["lr"] == 1e-4 and abl.config_key(cfg_lr) != abl.config_key(plain)
    args.b_anneal = True
    cfg_an = abl.row_config(args, "pcg", "full", 0, "k")
    assert abl.config_key(cfg_an) not in (abl.config_key(plain), abl.config_key(cfg_lr))
    ov = abl._b_overrides(cfg_an, 4)
    assert ov["lr"] == 1e-4 and ov["lr_cycle_epochs"] == 4  # one cycle over Stage B's epochs, over --set's 53
    # the row's model: AdamW at --b-lr, annealed over Stage B's 4 epochs to lr_min
    model = abl.build(abl.ROWS["baseline"], 0, {**cfg_an["overrides"], **ov}, prior="none")
    opt = model.configure_optimizers()
    optimizer, sched = opt["optimizer"], opt["lr_scheduler"]["scheduler"]
    assert [g["lr"] for g in optimizer.param_groups] == [1e-4, 1e-4]
    lrs = []
    for _ in range(4):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-4) and lrs[1] < lrs[0] and lrs[3] < 0.2 * lrs[0]
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.9e-4)  # epoch 4 would restart (peak x 0.9)


def test_staged_stage_a_resumes_after_a_budget_stop(abl, counted, tiny_synthetic, tmp_path, monkeypatch, capsys):
    # a budget that is spent once Stage A has started: it stops at Stage A's first curve point
    remaining = abl.Budget.remaining
    monkeypatch.setattr(abl.Budget, "remaining", lambda self: 0.0)
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "full", "--seeds", "0",
                          "--budget-minutes", "60")) == 0
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["complete"] is False and rep["stopped_before"] == "pcg / stage A / seed 0"
    assert counted == {"a": 1, "row": 0} and not list((tmp_path / "rows").glob("pcg/*.json"))
    (folder,) = (tmp_path / "cache").glob("stageA-*/")
    assert [json.loads(x)["step"] for x in (folder / "curve.jsonl").read_text().splitlines()] == [1]
    # the partial Stage A curve is reported and written beside the rows
    assert [r["step"] for r in rep["families"]["pcg"]["stage_a_partial"]["0"]] == [1]
    assert (tmp_path / "rows" / "pcg" / "stageA-curve-seed0-partial.csv").exists()
    # no budget: the rerun resumes Stage A from its checkpoint and runs the rows
    monkeypatch.setattr(abl.Budget, "remaining", remaining)
    loaded, load_stage_a = [], abl.load_stage_a

    def spy_load(model, path):  # each row's networks right after loading Stage A
        load_stage_a(model, path)
        loaded.append({f"{n}.{k}": v.clone() for n in ("depth_net", "pose_net")
                       for k, v in getattr(model, n).state_dict().items()})

    monkeypatch.setattr(abl, "load_stage_a", spy_load)
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "full", "--seeds", "0")) == 0
    assert "resuming from" in capsys.readouterr().out and counted == {"a": 2, "row": 2}
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["complete"] is True
    fam = rep["families"]["pcg"]
    assert [p["step"] for p in fam["stage_a"]["0"]["curve"]] == [1, 2]
    assert sorted(fam["rows"]) == ["baseline", "full"]
    # a third run trains nothing
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "full", "--seeds", "0")) == 0
    assert "done earlier" in capsys.readouterr().out and counted == {"a": 2, "row": 2}
    # Stage B started from exactly the weights of Stage A's last checkpoint
    state = torch.load(folder / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    assert len(loaded) == 2  # the two rows of the second run
    for got in loaded:
        assert got.keys() == state.keys() and all(torch.equal(got[k], state[k]) for k in state)


def test_staged_shared_stage_a_seed(abl, counted, tiny_synthetic, tmp_path):
    """By default one Stage A (--stage-a-seed) serves every seed; the seeds differ in Stage B only."""
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "--seeds", "0", "1",
                          "--stage-a-seed", "0", "--no-grids")) == 0
    assert counted == {"a": 1, "row": 2}
    rep = json.loads((tmp_path / "staged.json").read_text())
    fam = rep["families"]["pcg"]
    assert sorted(fam["stage_a"]) == ["0"] and sorted(fam["rows"]["baseline"]) == ["0", "1"]
    keys = {fam["rows"]["baseline"][s]["config"]["stage_a"] for s in ("0", "1")}
    assert len(keys) == 1
    seeds = {fam["rows"]["baseline"][s]["config"]["seed"] for s in ("0", "1")}
    assert seeds == {0, 1}


def test_stage_b_runs_exactly_b_steps_across_epochs(abl, tiny_synthetic, tmp_path, monkeypatch):
    """Stage B runs --b-steps optimizer steps even when they span several epochs of the data (an
    epoch-sliced budget would stop at each epoch's end and run fewer, silently)."""
    trainers, make_trainer = [], abl._trainer

    def keep(*args, **kwargs):
        trainers.append(make_trainer(*args, **kwargs))
        return trainers[-1]

    monkeypatch.setattr(abl, "_trainer", keep)
    argv = _args(tiny_synthetic, tmp_path, "--rows", "baseline", "--seeds", "0", "--no-grids")
    argv[argv.index("--b-steps") + 1] = "5"
    assert abl.main(argv) == 0
    from dcpi.data import SyntheticDataModule

    dm = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0)
    dm.setup("fit")
    per_epoch = len(dm.train_dataloader())
    assert per_epoch < 5  # the 5 steps span several epochs
    (trainer,) = trainers
    assert trainer.global_step == 5 and trainer.max_epochs == -(-5 // per_epoch) >= 2
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["families"]["pcg"]["rows"]["baseline"]["0"]["config"]["steps"] == 5


def test_stride_reaches_both_stages(abl, tiny_synthetic, tmp_path, monkeypatch):
    """--stride 2: Stage A (baseline.train_curve) and the Stage B row train on the sources t-2 and
    t+2, and Stage A's key records it; the GT-flow prior, stored for (t, t+1) only, is refused."""
    trainers, make_trainer = [], abl._trainer
    import lightning as L

    fits = []
    real_fit = L.Trainer.fit

    def recording_fit(self, model, *args, datamodule=None, **kwargs):
        fits.append(datamodule.ds_kwargs["stride"])
        return real_fit(self, model, *args, datamodule=datamodule, **kwargs)

    monkeypatch.setattr(L.Trainer, "fit", recording_fit)
    monkeypatch.setattr(abl, "_trainer", lambda *a, **k: trainers.append(make_trainer(*a, **k)) or trainers[-1])
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "--seeds", "0", "--no-grids",
                          "--stride", "2")) == 0
    assert fits == [2, 2]  # Stage A, then the baseline row
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["families"]["pcg"]["stage_a"]["0"]["config"]["stride"] == 2
    batch = next(iter(trainers[0].datamodule.train_dataloader()))
    assert batch["frame_ids"][0].tolist() == [0, -2, 2]
    with pytest.raises(SystemExit, match="--prior gt needs --stride 1"):
        abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "--stride", "2", "--prior", "gt"))


def _table_args(root, tmp_path, *extra):
    return _args(root, tmp_path, "--rows", "baseline", "full", "+CGDC", "--seeds", "0", "1", "--stage-a-per-seed",
                 *extra)


def test_staged_budget_stops_cleanly_between_units(abl, tiny_synthetic, tmp_path, capsys):
    assert abl.main(_table_args(tiny_synthetic, tmp_path, "--budget-minutes", "0")) == 0
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["complete"] is False and rep["stopped_before"] == "pcg / baseline / seed 0"
    assert not (tmp_path / "rows").exists() and not (tmp_path / "cache").exists()
    assert "rerun the same command to continue" in capsys.readouterr().out
    (tmp_path / "staged.json").unlink()  # the equals form dispatches to the staged protocol too
    assert abl.main(["--protocol=staged", "--data-root", str(tiny_synthetic), "--texture-contrast", "1",
                     "--budget-minutes", "0",
                     "--cache-dir", str(tmp_path / "cache"), "--results-dir", str(tmp_path / "rows"),
                     "--out", str(tmp_path / "staged.json")]) == 0
    assert json.loads((tmp_path / "staged.json").read_text())["complete"] is False


@pytest.mark.slow
def test_staged_ablation_end_to_end_resumes_and_caches(abl, counted, tiny_synthetic, tmp_path, monkeypatch):
    import shutil

    tiny_synthetic = Path(shutil.copytree(tiny_synthetic, tmp_path / "set"))  # pcg+normal writes into its set
    # a budget that runs out after the first row: the run stops cleanly before the next unit.
    # The checks, in order: before Stage A, at Stage A's two curve points, after Stage A, before row 2
    ticks = iter([False, False, False, False, True])
    monkeypatch.setattr(abl.Budget, "exhausted", lambda self: next(ticks, True))
    assert abl.main(_table_args(tiny_synthetic, tmp_path, "--budget-minutes", "60")) == 0
    assert counted == {"a": 1, "row": 1}
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["complete"] is False and rep["stopped_before"] == "pcg / full / seed 0"
    assert (tmp_path / "rows" / "pcg" / "baseline-seed0.json").exists()
    # the rerun skips the finished row and the cached Stage A, and finishes the table:
    # baseline and full with both seeds, +CGDC with the first seed only
    monkeypatch.setattr(abl.Budget, "exhausted", lambda self: False)
    assert abl.main(_table_args(tiny_synthetic, tmp_path)) == 0
    assert counted == {"a": 1 + 1, "row": 1 + 4}  # Stage A of seed 1; full and +CGDC of seed 0, two rows of seed 1
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["complete"] is True
    n_test = len(json.loads((tiny_synthetic / "meta.json").read_text())["test_frames"])
    fam = rep["families"]["pcg"]
    assert sorted(fam["rows"]) == ["+CGDC", "baseline", "full"]
    assert sorted(fam["rows"]["full"]) == ["0", "1"] and sorted(fam["rows"]["+CGDC"]) == ["0"]
    assert sorted(fam["stage_a"]) == ["0", "1"] and [p["step"] for p in fam["stage_a"]["0"]["curve"]] == [1, 2]
    c = fam["claims"]["full_beats_baseline_on_every_metric"]["intervals"]["abs_rel"]
    assert c["lo"] <= c["mean"] <= c["hi"] and c["n"] == n_test
    assert "| full | 0,1 | static |" in fam["table"]
    rows = tmp_path / "rows" / "pcg"
    assert (rows / "stageA-curve-seed0.csv").read_text().startswith("step,abs_rel_all")
    assert (rows / "stageA-curve-seed1.png").exists()
    assert (rows / "full-seed1.png").exists()  # image | depth | D^G | error
    # a fresh checkout has the rows but not the cache: the report keeps Stage A from the record
    # beside the rows, and nothing is trained again
    for f in (tmp_path / "cache").glob("stageA-*.json"):
        f.unlink()
    assert abl.main(_table_args(tiny_synthetic, tmp_path)) == 0
    assert counted == {"a": 2, "row": 5}
    again = json.loads((tmp_path / "staged.json").read_text())["families"]["pcg"]
    assert again["stage_a"] == fam["stage_a"] and again["table"] == fam["table"]
    rows_wall = sum(json.loads(f.read_text())["wall_s"] for f in rows.glob("*-seed*.json") if "stageA" not in f.name)
    a_wall = sum(r["wall_s"] for r in fam["stage_a"].values())
    assert again["wall_s"]["n_rows"] == 5 and again["wall_s"]["rows"] == pytest.approx(rows_wall)
    assert again["wall_s"]["total"] == pytest.approx(rows_wall + a_wall) and a_wall > 0
    # and when the budget stops a family's rows, the report still has the Stage A that finished
    (rows / "full-seed1.json").unlink()
    monkeypatch.setattr(abl.Budget, "exhausted", lambda self: True)
    assert abl.main(_table_args(tiny_synthetic, tmp_path, "--budget-minutes", "0")) == 0
    assert counted == {"a": 2, "row": 5}
    part = json.loads((tmp_path / "staged.json").read_text())
    assert part["stopped_before"] == "pcg / full / seed 1"
    # the partial table does not hide the finished one: it waits in "in_progress"
    assert part["families"]["pcg"]["table"] == fam["table"] and part["families"]["pcg"]["complete"] is True
    assert part["in_progress"]["pcg"]["stage_a"] == fam["stage_a"] and part["in_progress"]["pcg"]["complete"] is False
    assert "1" not in part["in_progress"]["pcg"]["rows"]["full"] and part["complete"] is False
    monkeypatch.setattr(abl.Budget, "exhausted", lambda self: False)
    row = json.loads((rows / "full-seed0.json").read_text())
    assert len(row["per_image"]["static"]["abs_rel"]) == n_test  # every test image, in order
    assert row["schedule"][0]["cpg_on"] and row["schedule"][0]["dpc_on"]  # Stage A was the warm-up
    assert row["config"]["clip"] == 1.0 and rep["args"]["pose_init_tz"] == -0.05
    # the SC-DepthV3-style family trains with the pseudo depth written into the set
    assert abl.main(_args(tiny_synthetic, tmp_path, "--families", "pcg+normal", "--rows", "baseline",
                          "--seeds", "0")) == 0
    assert counted == {"a": 3, "row": 6}
    assert any((tiny_synthetic / "training").glob("*/leres_depth/*.png"))
    rep = json.loads((tmp_path / "staged.json").read_text())
    assert rep["families"]["pcg+normal"]["rows"]["baseline"]["0"]["schedule"][0]["normal"] > 0
    # the same --out keeps the family of the earlier command, with that command's arguments
    assert rep["kept_from_earlier_runs"] == ["pcg"] and rep["families"]["pcg"]["args"]["families"] == ["pcg"]
    assert rep["families"]["pcg"]["stage_a"] == fam["stage_a"] and rep["families"]["pcg"]["complete"] is True
    assert rep["in_progress"]["pcg"]["complete"] is False  # carried until a run finishes the family
    assert rep["families"]["pcg+normal"]["args"]["families"] == ["pcg+normal"] and rep["complete"] is False


def test_scratch_protocol_refuses_an_epoch_longer_than_the_data(abl, tiny_synthetic, tmp_path):
    """The from-scratch protocol slices --steps into --epochs: a slice longer than the training split
    would end each epoch early and train fewer steps than asked, so it is an error naming the fix."""
    with pytest.raises(SystemExit, match=r"--steps 100 / --epochs 1 = 100 batches per epoch.*raise --epochs"):
        abl.main(["--data-root", str(tiny_synthetic), "--steps", "100", "--epochs", "1", "--batch-size", "2",
                  "--out", str(tmp_path / "t.md")])
    assert not (tmp_path / "t.md").exists()


def test_scratch_protocol_writes_each_row_at_once_and_a_rerun_skips_it(abl, tiny_synthetic, tmp_path, monkeypatch):
    """The from-scratch protocol writes every finished row to --results-dir at once; a rerun of the
    same configuration trains nothing and writes the same table; a changed default (or --steps)
    is another configuration and trains again; a spent --budget-minutes stops before a row and
    writes no partial table."""
    built = []
    build = abl.build
    monkeypatch.setattr(abl, "build", lambda *a, **k: built.append(a[0]) or build(*a, **k))
    def argv(steps=1, rows=("baseline", "+DPC"), *extra):
        return ["--data-root", str(tiny_synthetic), "--steps", str(steps), "--epochs", str(steps), "--batch-size",
                "2", "--rows", *rows, "--results-dir", str(tmp_path / "rows"), "--out", str(tmp_path / "t.md"), *extra]

    assert abl.main(argv()) == 0 and len(built) == 2
    rec = json.loads((tmp_path / "rows" / "+DPC-seed0.json").read_text())
    assert rec["config"]["switches"] == abl.ROWS["+DPC"] and rec["key"] == abl.config_key(rec["config"])
    assert len(rec["per_image"]["static"]["abs_rel"]) > 0 and rec["wall_s"] > 0
    first = json.loads((tmp_path / "t.json").read_text())
    # the paper's claims, judged on the per-image scores: +DPC - baseline is their mean difference; a
    # claim whose rows are missing (+CGDC, no BSCA, full) is not judged, and the report says so
    base = json.loads((tmp_path / "rows" / "baseline-seed0.json").read_text())
    want = float(np.mean(np.subtract(rec["per_image"]["all"]["abs_rel"], base["per_image"]["all"]["abs_rel"])))
    c = first["claims"]
    assert c["cgdc_largest_single_gain"]["dpc_vs_baseline"]["mean"] == pytest.approx(want, abs=1e-12)
    assert c["cgdc_largest_single_gain"]["holds"] is None and c["removing_bsca_hurts_dynamic_most"]["holds"] is None
    md = (tmp_path / "t.md").read_text()
    assert "2. CGDC gives the largest single gain: **not judged" in md and f"{want:+.4f} [" in md
    (tmp_path / "t.md").unlink()
    assert abl.main(argv()) == 0 and len(built) == 2  # nothing retrained
    again = json.loads((tmp_path / "t.json").read_text())
    assert again["results"] == first["results"] and again["kept_from_earlier_runs"] == ["baseline", "+DPC"]
    assert "kept from earlier runs: baseline, +DPC" in (tmp_path / "t.md").read_text()
    # a budget already spent: the row of a new configuration is not started, and no table is written
    (tmp_path / "t.md").unlink()
    assert abl.main(argv(2, ("baseline",), "--budget-minutes", "0")) == 0
    assert len(built) == 2 and not (tmp_path / "t.md").exists()
    # today's defaults are in the key: a changed default retrains the row
    defaults = abl.DCPIDepth.setting_defaults()
    monkeypatch.setattr(abl.DCPIDepth, "setting_defaults", staticmethod(lambda: {**defaults, "cpg_weight": 0.02}))
    assert abl.main(argv(1, ("+DPC",))) == 0 and built[2:] == [abl.ROWS["+DPC"]]


def test_masked_abs_rel_and_pose_errors_against_analytic_values(abl):
    """The diagnosis' scores: a depth twice the GT is Abs Rel 1 metric and 0 median-scaled (mean
    and median); an
    empty mask gives NaN; a pose rotated by 3 deg about y and translated sideways against a
    forward GT motion is 3 deg / 90 deg off, with its translation-norm ratio."""
    from dcpi.geometry import pose_vec2mat

    gt = 5.0 + torch.rand(2, 1, 6, 7)
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[1] = False
    metric = abl.masked_abs_rel(2 * gt, gt, mask, median_scale=False)
    scaled = abl.masked_abs_rel(2 * gt, gt, mask, median_scale=True)
    assert metric[0] == pytest.approx(1.0, abs=1e-6) and scaled[0] == pytest.approx(0.0, abs=1e-6)
    assert abl.masked_abs_rel(2 * gt, gt, mask, median_scale=False, stat="median")[0] == pytest.approx(1.0, abs=1e-6)
    assert all(v != v for v in (metric[1], scaled[1]))  # NaN: nothing to score
    T_gt = pose_vec2mat(torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]))
    T = pose_vec2mat(torch.tensor([[0.0, float(torch.deg2rad(torch.tensor(3.0))), 0.0, 0.5, 0.0, 0.0]]))
    err = abl.pose_errors(T, T_gt)
    assert err["rot_err_deg"][0] == pytest.approx(3.0, abs=1e-3)
    assert err["t_dir_err_deg"][0] == pytest.approx(90.0, abs=1e-3)
    assert err["rot_gt_deg"][0] == pytest.approx(0.0, abs=1e-2) and err["t_norm_ratio"][0] == pytest.approx(0.5)


def test_stage_a_diagnosis_control_is_exact_and_is_kept(abl, tiny_synthetic, tmp_path, capsys):
    """--diagnose scores D^G on Stage A's weights: from the GT flow and the GT pose (the control)
    it reproduces the GT depth, so the flow, pose and K conventions of the set and of eq. (6)
    agree; D^G from the untrained PoseNet's pose is worse. The record is written beside the rows
    and read back into the report by a rerun without --diagnose (nothing retrained)."""
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "--seeds", "0", "--diagnose")) == 0
    path = tmp_path / "rows" / "pcg" / "stageA-diagnosis-seed0.json"
    diag = json.loads(path.read_text())["diagnosis"]
    # per-image medians on the images whose camera moves at least 1 cm: the tiny set's validation
    # camera barely moves (flows of ~0.4 px; one frame pair 4 mm), where triangulation is ill-posed
    per = diag["per_image"]
    moving = [i for i, t in enumerate(per["gt_pose_t_norm"]) if t > 0.01]
    assert moving, per["gt_pose_t_norm"]
    assert max(per["dg_gt_flow_gt_pose_abs_rel_metric_median"][i] for i in moving) < 1e-3, per
    assert min(per["dg_gt_flow_gt_pose_valid_static"][i] for i in moving) > 0.2, per
    assert min(per["dg_gt_flow_posenet_abs_rel_median"][i] for i in moving) > 0.01, per
    assert diag["dis_epe_static_px"] >= 0 and diag["n_images"] > 0
    assert "GT flow + GT pose" in capsys.readouterr().out
    path.write_text(path.read_text().replace('"n_images"', '"n_images_marker": 1, "n_images"'))
    assert abl.main(_args(tiny_synthetic, tmp_path, "--rows", "baseline", "--seeds", "0")) == 0
    report = json.loads((tmp_path / "staged.json").read_text())
    assert report["families"]["pcg"]["stage_a_diagnosis"]["0"]["diagnosis"]["n_images_marker"] == 1


def test_a_changed_default_enters_the_keys_of_the_units_that_take_it(abl, monkeypatch):
    """LEGACY_DEFAULTS is DCPIDepth's defaults as the records were made. Today the gradient routing
    differs (the release's since 2026-12-20) and so does the photometric mean (Monodepth2's over all
    pixels since 2026-12-21). The units that take a changed default get it in their key, so they
    rerun: the routing (CPG-only) enters only the CPG rows, the photometric mean every unit. A unit
    that sets them itself (``--set``, ``--cpg-set``, as the records made before the switches) keeps
    its key. A further change (simulated by an older snapshot) enters the same way."""
    now = abl.DCPIDepth.setting_defaults()
    routing = {"cgdc_grad": ["depth", "pose_tz"], "dpc_grad": ["depth", "pose_tz"], "bsca_grad": ["flow"]}
    pm = {"photometric_mean": "all"}
    assert {k: v for k, v in now.items() if k in abl.LEGACY_DEFAULTS and abl.LEGACY_DEFAULTS[k] != v} == {**routing, **pm}
    args = type("A", (), dict(a_steps=800, a_epochs=8, a_every=None, batch_size=4, lr=1e-4, set=[], height=None,
                              width=None, clip=None, pose_init_tz=None, texture_contrast=1.0, b_steps=200,
                              b_lr=1e-4, prior="dis", cpg_set=[], b_anneal=True))()
    monkeypatch.setattr(abl, "_train_scenes_entry", lambda a: {})

    def keys():
        a_cfg = abl.stage_a_config(args, "pcg", 0, "fp")
        return a_cfg, {r: abl.row_config(args, "pcg", r, 0, "k") for r in ("baseline", "full")}

    a_cfg, rows = keys()
    assert a_cfg["changed_defaults"] == pm and rows["baseline"]["changed_defaults"] == pm
    assert rows["full"]["changed_defaults"] == {**pm, **routing}
    args.cpg_set = [f"{k}={json.dumps(v)}" for k, v in routing.items()]  # as the release-routing records
    assert keys()[1]["full"]["changed_defaults"] == pm
    args.set = ["photometric_mean=all"]  # as the records of the photometric-mean lever run
    a_cfg, rows = keys()
    assert "changed_defaults" not in a_cfg and all("changed_defaults" not in c for c in rows.values())
    args.set, args.cpg_set = [], []
    legacy = dict(abl.LEGACY_DEFAULTS, smoothness_weight=1e-4)
    monkeypatch.setattr(abl, "LEGACY_DEFAULTS", legacy)
    a_cfg, rows = keys()
    assert a_cfg["changed_defaults"] == {"smoothness_weight": 1e-3, **pm}  # the PCG stream's; not the routing
    assert rows["baseline"]["changed_defaults"] == {"smoothness_weight": 1e-3, **pm}
    assert rows["full"]["changed_defaults"] == {"smoothness_weight": 1e-3, **pm, **routing}
    args.set = ["smoothness_weight=1e-3", "photometric_mean=all"]
    args.cpg_set = [f"{k}={json.dumps(v)}" for k, v in routing.items()]
    a_cfg, rows = keys()
    assert "changed_defaults" not in a_cfg and all("changed_defaults" not in c for c in rows.values())


def _rows(shift: dict, metrics: list[str], n: int = 40) -> dict:
    """Per-image scores of constructed rows: each row is the baseline moved by ``shift[row][region]``
    (Abs Rel, Sq Rel, RMSE, RMSE log lower, delta1 higher by the same amount), with per-image noise."""
    import numpy as np

    g = np.random.default_rng(0)
    base = {r: {m: 0.2 + 0.02 * g.standard_normal(n) for m in metrics}
            for r in ("all", "static", "dynamic")}
    rows = {}
    for row, by_region in {"baseline": {}, **shift}.items():
        per = {r: {m: (v + (1 if m == "a1" else -1) * by_region.get(r, 0.0) + 0.001 * g.standard_normal(n)).tolist()
                   for m, v in ms.items()} for r, ms in base.items()}
        rows[row] = {0: {"per_image": per}}
    return rows


def test_claims_hold_fail_and_say_not_run(abl):
    """The three claims on constructed scores: each holds where its rows say so, fails where they do
    not, and is None where the table lacks the rows it needs."""
    good = {"full": {"all": 0.05, "static": 0.05, "dynamic": 0.05}, "+CGDC": {"all": 0.04}, "+DPC": {"all": 0.01},
            "no BSCA": {"all": 0.01, "static": 0.049, "dynamic": 0.0}}
    c = abl.claims(_rows(good, abl.METRICS), [0])
    assert c["full_beats_baseline_on_every_metric"]["holds"] is True
    assert c["cgdc_largest_single_gain"]["holds"] is True
    assert c["cgdc_largest_single_gain"]["cgdc_minus_dpc"]["mean"] == pytest.approx(0.01 - 0.04, abs=2e-3)
    assert c["removing_bsca_hurts_dynamic_most"]["holds"] is True  # dynamic +0.05, static +0.001
    bad = {**good, "full": {"all": -0.01, "static": 0.05, "dynamic": 0.05},  # full worse on the full image
           "+CGDC": {"all": 0.0},  # no gain: +DPC's is the larger
           "no BSCA": {"all": 0.0, "static": 0.0, "dynamic": 0.05}}  # as full on dynamic, worse on static
    c = abl.claims(_rows(bad, abl.METRICS), [0])
    assert c["full_beats_baseline_on_every_metric"]["holds"] is False
    assert c["cgdc_largest_single_gain"]["holds"] is False
    assert c["removing_bsca_hurts_dynamic_most"]["holds"] is False
    assert c["removing_bsca_hurts_dynamic_most"]["same_scores"] is False
    # both single rows lose against the baseline, +CGDC less than +DPC: that is no gain, so no largest gain
    losing = {**good, "+CGDC": {"all": -0.02}, "+DPC": {"all": -0.05}}
    c = abl.claims(_rows(losing, abl.METRICS), [0])["cgdc_largest_single_gain"]
    assert c["cgdc_minus_dpc"]["hi"] < 0 and c["cgdc_vs_baseline"]["lo"] > 0 and c["holds"] is False
    same = _rows(good, abl.METRICS)
    # the same model: every image scored alike
    same["no BSCA"] = {0: {"per_image": {r: dict(v) for r, v in same["full"][0]["per_image"].items()}}}
    c = abl.claims(same, [0])
    claim = c["removing_bsca_hurts_dynamic_most"]
    assert claim["same_scores"] is True and claim["holds"] is False and claim["dynamic"]["mean"] == 0
    only = {"full": good["full"]}  # a table of baseline and full only
    c = abl.claims(_rows(only, abl.METRICS), [0])
    assert c["full_beats_baseline_on_every_metric"]["holds"] is True
    assert c["cgdc_largest_single_gain"]["holds"] is None
    assert c["removing_bsca_hurts_dynamic_most"]["holds"] is None
    assert c["removing_bsca_hurts_dynamic_most"]["same_scores"] is None
    assert abl.claims({}, [0])["full_beats_baseline_on_every_metric"]["holds"] is None
