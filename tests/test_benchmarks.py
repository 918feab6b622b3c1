"""The benchmark scripts run end to end on tiny inputs (so they do not rot between releases),
and the ablation's CPG-input diagnostic is checked against the synthetic set's exact GT.
Timings are not asserted: speed is measured by the scripts, not by tests."""
import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    # not the session's tiny set (tests/conftest.py): the diagnostic's thresholds below were
    # measured on this one (6 frames at 64x192, its validation scene's motion)
    from dcpi.data import synthetic

    out = tmp_path_factory.mktemp("bench") / "set"
    synthetic.generate(out, scenes=1, val_scenes=1, test_scenes=1, frames=6, height=64, width=192, progress=False)
    return out


def _tiny(root) -> list[str]:
    """Dotted overrides that point configs/synthetic.yaml at a tiny set."""
    return [f"data.init_args.data_root={root}", "data.init_args.num_workers=0", "data.init_args.batch_size=2",
            "data.init_args.height=null", "data.init_args.width=null", "data.init_args.texture_contrast=null"]


def _run(script: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """``python benchmarks/<script>.py ARGS`` as a user runs it (the package installed, no path edits)."""
    res = subprocess.run([sys.executable, f"benchmarks/{script}.py", *args], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    if check:
        assert res.returncode == 0, res.stderr[-3000:]
    return res


@pytest.mark.slow
def test_ablation_scratch_protocol_end_to_end(tiny_set, tmp_path):
    """The scratch protocol: each row trained as `dcpi fit` trains it (4 epochs of one batch), the
    report's table with the intervals and claims, the schedule (CPG off in epoch 0, DPC from the
    first epoch > 2/3 * 4), the GT-flow control of the diagnosis, and a rerun that trains nothing."""
    out = tmp_path / "abl.md"
    argv = ["--protocol", "scratch", "--rows", "baseline", "full", "--diagnose", "--out", str(out), "--set",
            *_tiny(tiny_set), "trainer.max_epochs=4", "trainer.limit_train_batches=1",
            "model.init_args.loss.derotation=subtract"]
    _run("ablation", *argv)
    md = out.read_text()
    for row in ("baseline", "full"):
        for region in ("all", "static", "dynamic"):
            assert f"| {row} | 0 | {region} |" in md
    assert "model.init_args.loss.derotation=subtract" in md  # the command that made it
    assert {p.name for p in (tmp_path / "abl_rows").iterdir()} == {"baseline-seed0.json", "full-seed0.json"}
    res = json.loads(out.with_suffix(".json").read_text())
    full, base = res["rows"]["full"]["0"], res["rows"]["baseline"]["0"]
    assert full["config"]["model"]["init_args"]["loss"]["derotation"] == "subtract"
    assert [(e["cpg_on"], e["dpc_on"]) for e in full["schedule"]] == [(False, False), (True, False), (True, False),
                                                                      (True, True)]
    assert full["schedule"][0]["cgdc"] == 0 and full["schedule"][1]["cgdc"] > 0 and full["schedule"][3]["dpc"] > 0
    assert all(e["cgdc"] == e["dpc"] == e["bsca"] == 0 for e in base["schedule"])
    # depth from the GT flow and the GT pose is the GT depth (the control) where the camera moves at
    # least 1 cm (this tiny validation scene moves 2-16 mm per frame; near no motion triangulation is ill-posed)
    per = res["diagnostics"]["per_image"]
    moving = [i for i, t in enumerate(per["gt_pose_t_norm"]) if t > 0.01]
    assert moving, per["gt_pose_t_norm"]
    for tag in ("dg_gt_flow_gt_pose", "dg_gt_flow_gt_pose_paper"):
        assert max(per[f"{tag}_abs_rel_metric_median"][i] for i in moving) < 1e-3
        assert min(per[f"{tag}_within10pct"][i] for i in moving) > 0.8
    assert min(per["dg_dis_gt_pose_abs_rel_metric_median"][i] for i in moving) > 1e-3
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "abl_rows").iterdir()}
    _run("ablation", *argv)
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "abl_rows").iterdir()} == before  # nothing retrained
    bad = _run("ablation", "--protocol", "scratch", "--rows", "nope", "--out", str(tmp_path / "x.md"), check=False)
    assert bad.returncode != 0 and "--rows: no nope in configs/ablation" in bad.stderr


@pytest.mark.slow
def test_ablation_staged_driver_writes_its_report(tiny_set, tmp_path):
    """The staged driver: one family's rows through the library, the report (JSON without the
    per-image scores, which stay in the row files, and its markdown table); an earlier driver's
    report at --out is replaced, not merged."""
    out = tmp_path / "staged.json"
    out.write_text(json.dumps({"families": {"pcg+normal": {"table": "old"}}, "args": {}}))
    res = _run("ablation", "--rows", "baseline", "--seeds", "0", "--a-steps", "1", "--a-every", "1", "--b-steps", "1",
               "--no-grids", "--cache-dir", str(tmp_path / "cache"), "--out", str(out), "--set", *_tiny(tiny_set))
    assert "a report of another format" in res.stdout
    rep = json.loads(out.read_text())
    assert rep["format"] == "dcpi.experiments.staged/1" and rep["complete"] and list(rep["families"]) == ["pcg"]
    rec = rep["families"]["pcg"]["rows"]["baseline"]["0"]
    assert "per_image" not in rec and rec["regions"]["static"]["abs_rel"] > 0
    assert "per_image" in json.loads((tmp_path / "staged_rows" / "pcg" / "baseline-seed0.json").read_text())
    assert "| baseline | 0 | static |" in out.with_suffix(".md").read_text()
    assert rep["families"]["pcg"]["command"][:2] == ["python", "benchmarks/ablation.py"]


def test_benchmark_defaults_are_the_dataclass_and_config_values():
    """No benchmark restates a default that a config or a dataclass holds: the staged protocol's
    options print the StagedProtocol fields' defaults, baseline.py's curve options Stage A's, and
    neither script has an option for a model, data or trainer value (those are dotted --set
    overrides of the config files)."""
    import dataclasses

    from dcpi.experiments.staged import StagedProtocol

    want = {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
            for f in dataclasses.fields(StagedProtocol)}
    abl = _run("ablation", "--help").stdout
    flat = " ".join(abl.split("options:", 1)[1].split())  # the options' entries, not the usage line
    for name, value in want.items():
        flag = "--" + name.replace("_", "-")
        m = re.search(re.escape(flag) + r"[ ,].*?\(default: (.*?)\)", flat)
        assert m and m.group(1) == str(value), (flag, m and m.group(1), value)
    base = " ".join(_run("baseline", "--help").stdout.split("options:", 1)[1].split())
    for flag, name in (("--steps", "a_steps"), ("--every", "a_every"), ("--anneal", "a_anneal")):
        m = re.search(re.escape(flag) + r"[ ,].*?\(default: (.*?)[,)]", base)
        assert m and m.group(1) == str(want[name]), (flag, m and m.group(1))
    for text in (abl, base):
        for restated in ("--lr", "--batch-size", "--height", "--width", "--clip", "--texture-contrast", "--stride",
                         "--pose-init-tz", "--data-root", "--epochs"):
            assert not re.search(re.escape(restated) + r"\b", text), restated
    assert "configs/synthetic.yaml" in abl and "configs/synthetic.yaml" in base


def test_no_benchmark_edits_sys_path_or_imports_another():
    """The scripts import the installed package and the library, never each other or by path."""
    import ast

    scripts = sorted((ROOT / "benchmarks").glob("*.py"))
    names = {p.stem for p in scripts}
    for path in [*scripts, *sorted((ROOT / "dcpi" / "experiments").glob("*.py"))]:
        text = path.read_text()
        assert "sys.path" not in text and "legacy" not in text.lower(), path
        for node in ast.walk(ast.parse(text)):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(m.split(".")[0] in names for m in mods), (path, mods)


@pytest.mark.slow
def test_speed_script_end_to_end(capsys):
    speed = _load("speed")
    assert speed.main(["--height", "64", "--width", "192", "--batch", "1", "--iters", "1",
                       "--backbones", "lite-mono-tiny"]) == 0
    out = capsys.readouterr().out
    row = [line for line in out.splitlines() if line.startswith("| lite-mono-tiny |") and "| PCG, " not in line]
    assert len(row) == 1
    cells = [c.strip() for c in row[0].strip("|").split("|")]
    assert len(cells) == 9 and all(c != "nan" for c in cells[1:]), row
    paired = [line for line in out.splitlines() if line.startswith("| lite-mono-tiny | 64x192 | PCG, eager loss |")]
    assert len(paired) == 1 and paired[0].rstrip(" |").rsplit("| ", 1)[1] in ("met", "not met", "undecided"), paired
    faults = [line for line in out.splitlines() if line.startswith("| faults | lite-mono-tiny | 64x192 |")]
    assert len(faults) == 1, out
    counts = [c.strip() for c in faults[0].strip("|").split("|")][3:]
    assert len(counts) == 5 and all(c.isdigit() for c in counts), faults  # pcg, nets, full, noflow, nets_flow


def test_speed_pcg_only_times_the_goals_steps_only(monkeypatch):
    """--pcg-only builds and times only the PCG and networks-only steps (the full-step kinds are
    NaN, not measured), and still gives the goal's paired ratio."""
    speed = _load("speed")
    timed = []

    def interleaved(fns, iters, rounds=None, **kw):  # the kinds that would be timed; 1 s each
        timed.append(sorted(fns))
        rounds.update({k: [1.0] * iters for k in fns})
        return {k: 1.0 for k in fns}

    monkeypatch.setattr(speed, "_interleaved", interleaved)
    t = speed.time_training("lite-mono-tiny", 1, 64, 192, 1, full=False)
    assert timed == [["nets", "pcg"]] and sorted(t["rounds"]) == ["nets", "pcg"]
    assert t["pcg"] == t["nets"] == 1.0 and all(t[k] != t[k] for k in ("full", "noflow", "nets_flow"))
    speed.time_training("lite-mono-tiny", 1, 64, 192, 1)
    assert timed[1] == ["full", "nets", "nets_flow", "noflow", "pcg"]


def test_speed_times_each_cpu_precision_combination_against_float32(monkeypatch, capsys):
    """Issue #40's matrix: each combination of --precision / --channels-last gets its own model (its
    settings applied) and both step kinds, all in one interleaved call; the table pairs each with the
    float32 contiguous baseline. Timings stubbed: a combination's time is 1 s, 2 s for bf16."""
    speed = _load("speed")
    assert speed.combinations(["bf16-mixed"], True, False) == [
        ("32", False, False), ("32", True, False), ("bf16-mixed", False, False), ("bf16-mixed", True, False)]
    assert speed.combinations([], False, True) == [("32", False, False), ("32", False, True)]
    calls = []

    def interleaved(fns, iters, rounds=None, **kw):
        calls.append(sorted((k, speed.combo_label(c)) for k, c in fns))
        t = {k: 2.0 if k[1][0] == "bf16-mixed" else 1.0 for k in fns}
        rounds.update({k: [v] * iters for k, v in t.items()})
        return t

    monkeypatch.setattr(speed, "_interleaved", interleaved)
    built = []
    real_build = speed.build_model
    monkeypatch.setattr(speed, "build_model", lambda *a, **kw: built.append(kw) or real_build(*a, **kw))
    from dcpi import settings

    with settings.overridden():  # --kernel torch (no build of the C++ kernel for a test of the table), undone after
        assert speed.main(["--matrix-only", "--precision", "bf16-mixed", "--channels-last", "--sizes", "64x192:1",
                           "--iters", "2", "--backbones", "lite-mono-tiny", "--kernel", "torch"]) == 0
    labels = ["32", "32+channels_last", "bf16-mixed", "bf16-mixed+channels_last"]
    assert calls == [sorted((k, lb) for k in ("full", "nets") for lb in labels)]  # one call: interleaved
    assert [(b["cpu_precision"], b["channels_last"], b["compiled"]) for b in built] == [
        ("32", False, False), ("32", True, False), ("bf16-mixed", False, False), ("bf16-mixed", True, False)]
    out = capsys.readouterr().out
    assert "B=1" in out and "bf16: " in out
    rows = {line.split("|")[4].strip(): [c.strip() for c in line.strip("|").split("|")]
            for line in out.splitlines() if line.startswith("| lite-mono-tiny | 64x192 | 1 |")}
    assert list(rows) == labels
    assert rows["32"][6:] == ["1.000", "[1.000, 1.000]", "1.000", "[1.000, 1.000]"]
    assert rows["bf16-mixed+channels_last"][6] == rows["bf16-mixed+channels_last"][8] == "2.000"
    assert "| PCG step ms |" not in out  # --matrix-only: not the other tables
    with pytest.raises(SystemExit):
        speed.main(["--matrix-only", "--backbones", "lite-mono-tiny"])


def test_speed_paired_ratio_and_rotation():
    """The per-round ratio's median and bootstrap interval, the verdict, and the rotated order
    (dcpi.experiments.timing, which speed.py times with)."""
    from dcpi.experiments import timing as speed
    den = [1.0, 2.0, 1.5, 1.0, 3.0, 2.5, 1.2, 1.8]
    med, lo, hi = speed.paired_ratio([1.2 * d for d in den], den)
    assert abs(med - 1.2) < 1e-12 and abs(lo - 1.2) < 1e-12 and abs(hi - 1.2) < 1e-12  # exact pairs: no spread
    # a drift shared by both calls of a round cancels in the pairs, not in the ratio of medians
    med, lo, hi = speed.paired_ratio([1.05 * d + 0.01 * (-1) ** i for i, d in enumerate(den)], den)
    assert lo <= med <= hi and 1.03 < lo and hi < 1.07
    assert speed.verdict(1.05, 1.09, 1.10) == "met" and speed.verdict(1.11, 1.2, 1.10) == "not met"
    assert speed.verdict(1.08, 1.12, 1.10) == "undecided"
    with pytest.raises(ValueError, match="equal, nonzero"):
        speed.paired_ratio([1.0], [1.0, 2.0])
    calls, rounds = [], {}
    med = speed.interleaved({k: (lambda k=k: calls.append(k)) for k in "abc"}, iters=3, warmup=0, rounds=rounds)
    assert calls == list("abcbcacab") and sorted(rounds) == ["a", "b", "c"] and all(len(v) == 3 for v in rounds.values())
    assert set(med) == {"a", "b", "c"}


# the staged protocol's tests are in tests/test_staged.py


@pytest.mark.slow
def test_baseline_curve_script_resumes_and_stops_on_budget(tiny_set, tmp_path):
    """benchmarks/baseline.py: a curve point (and a resumable checkpoint) every --every steps; a
    rerun with more steps continues from the checkpoint and keeps the earlier points; CSV/PNG; a
    folder of another configuration is refused."""
    from dcpi.experiments.curves import read_curve

    out = tmp_path / "curve"
    args = ["--every", "2", "--out", str(out), "--set", *_tiny(tiny_set)]
    _run("baseline", "--steps", "2", *args)
    rows = read_curve(out)
    assert [r["step"] for r in rows] == [2]
    assert all(0 < r["abs_rel_static"] < 10 and 0 <= r["a1_static"] <= 1 and r["t_pred"] > 0 for r in rows)
    assert abs(rows[0]["t_pred"] - 0.05) < 0.03  # the config's pose prior is in effect
    assert "resuming from" in _run("baseline", "--steps", "4", *args).stdout
    rows2 = read_curve(out)
    assert [r["step"] for r in rows2] == [2, 4] and rows2[:1] == rows
    assert (out / "curve.csv").read_text().count("\n") == 3 and (out / "curve.png").stat().st_size > 0
    res = _run("baseline", "--steps", "8", "--budget-minutes", "0", *args)  # stops at the next point
    assert "budget of 0.0 min reached at step 6" in res.stdout
    assert [r["step"] for r in read_curve(out)] == [2, 4, 6]
    other = _run("baseline", "--steps", "8", *args, "model.init_args.optim.lr=1e-3", check=False)
    assert other.returncode != 0 and "records another configuration" in other.stderr


def test_compare_rows_is_the_paired_difference(tmp_path):
    """benchmarks/compare_rows.py: A - B per region and metric, paired over the same images; an
    empty region gives no interval; records of different test sets are refused."""
    import numpy as np

    from dcpi.eval.stats import paired_bootstrap
    from dcpi.experiments import compare as cmp

    rng = np.random.default_rng(0)
    metrics = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1"]
    per = {r: {m: rng.uniform(0.1, 0.3, 40).tolist() for m in metrics} for r in ("all", "static", "dynamic")}
    per["dynamic"] = {m: [float("nan")] * 40 for m in metrics}  # no dynamic pixels anywhere
    worse = {r: {m: [v + 0.01 + 0.001 * i for i, v in enumerate(vals)] for m, vals in by.items()}
             for r, by in per.items()}
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"per_image": worse}))
    b.write_text(json.dumps({"per_image": per}))
    res = cmp.compare(cmp.load_row(a), cmp.load_row(b))
    want = paired_bootstrap(worse["static"]["abs_rel"], per["static"]["abs_rel"])
    assert res["static"]["abs_rel"] == want
    assert res["all"]["rmse"].mean == pytest.approx(0.01 + 0.001 * 19.5) and res["all"]["rmse"].lo > 0
    assert res["dynamic"]["abs_rel"] is None
    assert list(res) == ["all", "static", "dynamic"] and list(res["all"]) == metrics  # the records' own
    with pytest.raises(ValueError, match="no 'a2'"):
        cmp.compare(cmp.load_row(a), cmp.load_row(b), ["a2"])
    out = _run("compare_rows", str(a), str(b), "--metrics", "abs_rel").stdout
    assert f"| static | {want.mean:+.4f} [{want.lo:+.4f}, {want.hi:+.4f}] |" in out and "| dynamic | - |" in out
    short = {r: {m: v[:39] for m, v in by.items()} for r, by in per.items()}
    b.write_text(json.dumps({"per_image": short}))
    with pytest.raises(ValueError, match="different test sets: 40 vs 39"):
        cmp.compare(cmp.load_row(a), cmp.load_row(b), names=(str(a), str(b)))
    b.write_text(json.dumps({"regions": {}}))
    with pytest.raises(ValueError, match="b.json: no per_image"):
        cmp.load_row(b)


def test_compare_rows_averages_seeds_per_image(tmp_path):
    """Several records per side (one per seed, comma-separated) are averaged per test image
    before the paired difference, as the staged table's seeded rows are; unequal counts per side
    and records of another test set are refused."""
    import numpy as np

    from dcpi.eval.stats import paired_bootstrap
    from dcpi.experiments import compare as cmp

    rng = np.random.default_rng(1)
    recs = {}
    for name in ("a0", "a1", "b0", "b1"):
        recs[name] = {r: {"abs_rel": rng.uniform(0.1, 0.3, 30).tolist()} for r in ("all", "static")}
        (tmp_path / f"{name}.json").write_text(json.dumps({"per_image": recs[name]}))
    a_spec, b_spec = f"{tmp_path / 'a0.json'},{tmp_path / 'a1.json'}", f"{tmp_path / 'b0.json'},{tmp_path / 'b1.json'}"
    mean = lambda x, y: ((np.asarray(recs[x]["static"]["abs_rel"]) + recs[y]["static"]["abs_rel"]) / 2)  # noqa: E731
    want = paired_bootstrap(mean("a0", "a1"), mean("b0", "b1"))
    res = cmp.compare(cmp.load_rows(a_spec), cmp.load_rows(b_spec))
    assert res["static"]["abs_rel"].mean == pytest.approx(want.mean, abs=1e-12)
    assert res["static"]["abs_rel"].lo == pytest.approx(want.lo, abs=1e-12)
    single = cmp.compare(cmp.load_rows(str(tmp_path / "a0.json")), cmp.load_rows(str(tmp_path / "b0.json")))
    assert single["static"]["abs_rel"].mean != pytest.approx(want.mean, abs=1e-6)  # the average is not one seed
    assert "| static |" in _run("compare_rows", a_spec, b_spec).stdout
    bad = _run("compare_rows", a_spec, str(tmp_path / "b0.json"), check=False)
    assert bad.returncode != 0 and "error: A lists 2 records and B 1" in bad.stderr
    (tmp_path / "b1.json").write_text(json.dumps({"per_image": {r: {"abs_rel": [0.2] * 29} for r in ("all", "static")}}))
    with pytest.raises(ValueError, match="b1.json: per_image.all.abs_rel"):
        cmp.load_rows(b_spec)


def test_depth_bands_split_the_protocols_static_scores_by_gt_depth(tiny_set):
    """A prediction that is the GT clamped at 20 m (the median of the valid GT is below 20 m, so
    median scaling leaves it as it is): the bands below 20 m score exactly 0, those above score
    what the GT alone says (Abs Rel mean(1 - 20/gt), δ1 the share below 25 m); the shares are
    those of the static pixels the protocol scores (GT in (1e-3, 80), no sky, not dynamic)."""
    import numpy as np
    import torch

    from dcpi.data import SyntheticDataModule
    from dcpi.experiments.bands import band_stats, table

    dm = SyntheticDataModule(str(tiny_set), batch_size=2, num_workers=0, height=64, width=192)
    dm.setup("test")
    batches = list(dm.test_dataloader())
    gts = iter([b["depth_gt"] for b in batches])
    static = []
    for b in batches:
        gt = b["depth_gt"][:, 0].numpy()
        valid = (gt > 1e-3) & (gt < 80) & b["eval_mask"][:, 0].numpy().astype(bool)
        assert all(np.median(g[v]) < 20 for g, v in zip(gt, valid, strict=True))  # the premise of the expected values
        static.append(gt[valid & ~b["dynamic_mask"][:, 0].numpy().astype(bool)])
    static = np.concatenate(static)

    def predict(images):
        gt = next(gts)
        assert gt.shape[-2:] == images.shape[-2:] and gt.shape[0] == images.shape[0]
        return torch.where(gt > 0, gt.clamp(max=20.0), torch.ones_like(gt))

    rows = band_stats(predict, batches, (0.0, 10.0, 20.0, 40.0, 80.0))
    assert [r["lo"] for r in rows] == [0.0, 10.0, 20.0, 40.0, None]
    for r in rows[:4]:
        m = (static >= r["lo"]) & (static < r["hi"])
        assert r["pixels"] == int(m.sum()) and r["share"] == pytest.approx(m.mean())
        if r["hi"] <= 20:
            assert r["abs_rel"] == pytest.approx(0.0, abs=1e-6) and r["a1"] == 1.0
        else:
            assert m.any()
            assert r["abs_rel"] == pytest.approx(float(np.mean(1 - 20 / static[m])), rel=1e-5)
            assert r["a1"] == pytest.approx(float(np.mean(static[m] < 25)))
            assert r["pred_over_gt"] == pytest.approx(float(np.mean(20 / static[m])), rel=1e-5)
    assert rows[-1]["share"] == 1.0 and rows[-1]["pixels"] == static.size
    assert "| 20-40 m |" in table(rows)


@pytest.mark.slow
def test_depth_bands_script_end_to_end(tiny_set, tmp_path):
    """The documented command on a Stage A weights file; bad bands are refused before anything loads."""
    import torch

    from dcpi.experiments.runs import build

    unit = build([str(ROOT / "configs" / "synthetic.yaml"), str(ROOT / "configs" / "ablation" / "baseline.yaml")],
                 _tiny(tiny_set))
    weights = tmp_path / "stageA-x.pt"
    torch.save({"depth_net": unit.model.depth_net.state_dict(), "pose_net": unit.model.pose_net.state_dict()}, weights)
    out = _run("depth_bands", "--weights", str(weights), "--bands", "0", "20", "80", "--set", *_tiny(tiny_set)).stdout
    assert "| 0-20 m |" in out and "| 20-80 m |" in out and "| all (pooled) | 1.000 |" in out
    bad = _run("depth_bands", "--weights", str(weights), "--bands", "20", "10", check=False)
    assert bad.returncode != 0 and "increasing" in bad.stderr


def test_flow_prior_script_end_to_end(tiny_set, tmp_path):
    """benchmarks/flow_prior.py as documented (docs/flow.md): DIS and a flow-net YAML (the shipped
    prior's config) on the tiny set's validation scenes, with --cost; a bad prior is refused."""
    out_md = tmp_path / "report.md"
    net = tmp_path / "net.yaml"
    net.write_text(f"class_path: dcpi.flow.RAFTLevelsFlowNet\ninit_args:\n  num_flow_updates: 2\n  input_scale: 2.0\n"
                   f"  weights_path: {ROOT / 'weights' / 'flow-synthetic-64x224.pt'}\n")
    res = _run("flow_prior", "--prior", "dis", f"mine={net}", "--cost", "--iters", "1", "--out", str(out_md),
               "--set", *_tiny(tiny_set))
    text = out_md.read_text()
    assert text in res.stdout and "| gt_flow | 0.000 | 0.000 | 0.0 |" in text and "| mine |" in text and "| dis |" in text
    assert "/ networks-only step" in text and "D^G (metric, GT pose) Abs Rel by GT depth band" in text
    bad = _run("flow_prior", "--prior", "x=no/such.ckpt", check=False)
    assert bad.returncode != 0 and "no/such.ckpt" in bad.stderr


def test_kernel_ab_names_a_revision_it_cannot_read(capsys):
    """benchmarks/kernel_ab.py: a base revision without the kernel's source is exit status 2 with
    a line that names the file and the revision (before anything is built)."""
    bench = _load("kernel_ab")
    assert bench.main(["--base", "no-such-revision-xyz"]) == 2
    err = capsys.readouterr().err
    assert "dcpi/losses/csrc/photometric.cpp" in err and "no-such-revision-xyz" in err


def test_loss_ab_names_a_revision_it_cannot_read(capsys):
    """benchmarks/loss_ab.py: a base revision it cannot read is exit status 2 with a line that names
    the file and the revision."""
    bench = _load("loss_ab")
    assert bench.main(["--base", "no-such-revision-xyz"]) == 2
    err = capsys.readouterr().err
    assert "dcpi/losses/objective.py" in err and "no-such-revision-xyz" in err


def test_loss_ab_times_both_sides_and_checks_their_bits(capsys):
    """A tiny run against HEAD's objective.py prints the bits check and both timings; the bits check
    itself tells equal from unequal results."""
    import torch

    bench = _load("loss_ab")
    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("no git history")
    import tests.test_loss_equality as tle

    size = (tle.H, tle.W)
    assert bench.main(["--base", "HEAD", "--sizes", "16x24", "--rounds", "2", "--profile", "1"]) == 0
    assert (tle.H, tle.W) == size  # the loss-equality batch's size is put back for the tests after
    out = capsys.readouterr().out
    assert "profile of the new side, 1 steps" in out and "| `" in out
    assert re.search(r"16x24: bits (equal|differ).*old [\d.]+ ms, new [\d.]+ ms, new / old [\d.]+ \[", out), out
    terms = {"a": torch.tensor(1.0)}
    g = [torch.tensor([1.0, 2.0])]
    assert bench._same_bits(({"terms": terms}, g), ({"terms": terms}, [x.clone() for x in g]))[0]
    equal, rel = bench._same_bits(({"terms": terms}, g), ({"terms": terms}, [torch.tensor([1.0, 2.5])]))
    assert not equal and rel == pytest.approx(0.2)
