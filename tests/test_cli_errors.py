"""The command line's part of issue 39's bad-input probe: values out of range, a YAML syntax error
in one of several config files, a failed fit's run folder, and errors raised while the model and
data are built (one ``error:`` line with the original message; the data paths checked first)."""
from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from dcpi import cli
from dcpi.callbacks import DiscardEmptyRun
from dcpi.clitools import CLIError, check_config_files, original_error
from dcpi.data.paths import data_path_problems
from dcpi.data.synthetic.write import LineCounter, progress_counter
from dcpi.losses.objective import LossConfig
from dcpi.losses.schedule import CPGSchedule
from dcpi.optim import OptimConfig

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "synthetic.yaml")


def error_lines(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]


# ------------------------------------------------------------------ 3. ranges where they are parsed
@pytest.mark.parametrize("cls, field, value", [
    (LossConfig, "cpg_weight", -1.0), (LossConfig, "dpc_weight", -0.2), (LossConfig, "bsca_weight", -1e-3),
    (LossConfig, "smoothness_weight", -1e-3), (LossConfig, "normal_weight", -0.01), (LossConfig, "ssim_alpha", 1.5),
    (LossConfig, "cgdc_outlier", -2.0), (LossConfig, "dpc_outlier", -0.2), (LossConfig, "min_depth", 0.0),
    (LossConfig, "min_parallax", -0.1), (LossConfig, "cpg_weight", float("nan")),
    (OptimConfig, "lr", 0.0), (OptimConfig, "weight_decay", -0.01), (OptimConfig, "lr_cycle_decay", 1.5),
    (OptimConfig, "lr_cycle_epochs", 0), (CPGSchedule, "dpc_start_fraction", 1.5),
    (CPGSchedule, "cpg_warmup_epochs", -1),
])
def test_out_of_range_settings_are_refused_naming_the_field(cls, field, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field} must be in"):
        cls(**{field: value})


def test_the_defaults_and_the_edges_of_the_ranges_are_accepted():
    LossConfig(), OptimConfig(), CPGSchedule()
    LossConfig(cpg_weight=0.0, ssim_alpha=1.0, cgdc_outlier=None, dpc_outlier=0.0, normal_weight=0.0)
    CPGSchedule(dpc_start_fraction=0.0, cpg_warmup_epochs=0)
    with pytest.raises(ValueError, match="max_depth .* must be larger than min_depth"):
        LossConfig(min_depth=10.0, max_depth=5.0)


def test_a_negative_loss_weight_on_the_command_line_is_one_error_line(capsys):
    assert cli.main(["fit", "--config", CONFIG, "--model.init_args.loss.cpg_weight", "-1", "--trainer.max_steps", "1"]) == 2
    lines = error_lines(capsys)
    assert len(lines) == 1 and "LossConfig.cpg_weight must be in [0, inf), got -1.0" in lines[0], lines


# ------------------------------------------------------------------ 12. a YAML error names its file
def test_a_yaml_syntax_error_names_the_file_and_line(tmp_path, capsys):
    bad = tmp_path / "override.yaml"
    bad.write_text("trainer:\n  max_epochs: 1\n bad: [\n")
    assert cli.main(["fit", "--config", CONFIG, "--config", str(bad)]) == 2
    lines = error_lines(capsys)
    assert len(lines) == 1 and str(bad) in lines[0] and "line 3" in lines[0], lines


def test_a_yaml_error_in_an_included_config_file_names_that_file(tmp_path):
    (tmp_path / "frag").mkdir()
    bad = tmp_path / "frag" / "net.yaml"
    bad.write_text("class_path: dcpi.models.ResNet18DepthNet\ninit_args: {pretrained: false\n")
    top = tmp_path / "top.yaml"
    top.write_text("model:\n  init_args:\n    depth_net: frag/net.yaml\n")
    with pytest.raises(CLIError, match=re.escape(str(bad)) + r", line \d+"):
        check_config_files(["fit", f"--config={top}"])
    check_config_files(["fit", "--config", CONFIG])  # the shipped configs and their fragments parse


# ------------------------------------------------------------------ 15. a failed fit leaves no run folder
def test_a_fit_that_fails_before_its_first_step_leaves_no_run_folder(tmp_path, capsys):
    empty = tmp_path / "empty_root"
    empty.mkdir()
    logs = tmp_path / "logs"
    args = ["fit", "--config", CONFIG, "--data.class_path", "dcpi.data.FolderDataModule",
            "--data.init_args.data_root", str(empty), "--trainer.logger.init_args.save_dir", str(logs)]
    assert cli.main(args) == 2
    assert "train.txt" in error_lines(capsys)[0]
    assert not logs.exists(), sorted(str(p) for p in logs.rglob("*"))
    # a run folder that was there before (a resumed run's) stays, with its files
    kept = logs / "synthetic" / "version_0"
    kept.mkdir(parents=True)
    (kept / "notes.txt").write_text("mine")
    assert cli.main([*args, "--trainer.logger.init_args.version", "0"]) == 2
    assert (kept / "notes.txt").read_text() == "mine"


def test_discard_empty_run_keeps_a_folder_with_anything_but_opening_files(tmp_path):
    run = tmp_path / "version_3"
    run.mkdir()
    (run / "events.out.tfevents.1.host.0").write_bytes(b"")
    (run / "hparams.yaml").write_text("{}")
    assert DiscardEmptyRun.only_opening_files(run)
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "last.ckpt").write_bytes(b"x")
    assert not DiscardEmptyRun.only_opening_files(run)


# ------------------------------------------------------------------ 16. errors while building
def test_the_design_cards_command_without_data_and_weights_says_both_in_one_line(tmp_path, monkeypatch, capsys):
    """`python cli.py fit --config configs/ddad.yaml` on a machine set up today: no DDAD data and no
    way to download the PoseNet's ImageNet weights. One line says both; no union dump."""
    import dcpi.models.weights as weights

    def offline(fn, what):
        raise OSError("[Errno -2] Name or service not known (simulated offline)")

    monkeypatch.setattr(weights, "fetch_pretrained", offline)
    monkeypatch.chdir(tmp_path)  # configs/data/ddad.yaml's data/ddad is relative to the working folder
    assert cli.main(["fit", "--config", str(ROOT / "configs" / "ddad.yaml")]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err
    line = lines[0]
    assert "data.init_args.data_root data/ddad does not exist" in line
    assert "could not be downloaded" in line and "weights_path" in line and "pretrained" in line
    assert line.index("data_root") < line.index("could not be downloaded")  # the data first
    for dump in ("Union subtypes", "Given value", "Namespace(", "Traceback"):
        assert dump not in err


def test_original_error_finds_the_constructors_exception_under_jsonargparse():
    from jsonargparse import ArgumentParser

    p = ArgumentParser()
    p.add_argument("--loss", type=LossConfig)
    cfg = p.parse_object({"loss": {"cpg_weight": 0.5}})
    cfg.loss.cpg_weight = -2.0
    with pytest.raises(Exception) as e:
        p.instantiate_classes(cfg)
    cause = original_error(e.value)
    assert isinstance(cause, ValueError) and str(cause) == "LossConfig.cpg_weight must be in [0, inf), got -2.0"


def test_data_path_problems_names_each_path(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    cfg = {"class_path": "dcpi.data.KittiDataModule",
           "init_args": {"data_root": str(f), "split_dir": str(tmp_path / "nope"), "gt_depths_path": str(tmp_path)}}
    problems = data_path_problems(cfg)
    assert problems == [f"data.init_args.data_root {f} is a file, not a folder",
                        f"data.init_args.split_dir {tmp_path / 'nope'} does not exist ({tmp_path / 'nope'})",
                        f"data.init_args.gt_depths_path {tmp_path} is a folder, not a file"]
    # the synthetic set makes its missing root itself; a file there is still an error
    syn = "dcpi.data.SyntheticDataModule"
    assert data_path_problems({"class_path": syn, "init_args": {"data_root": str(tmp_path / "new")}}) == []
    assert data_path_problems({"class_path": syn, "init_args": {"data_root": str(f)}}) == \
        [f"data.init_args.data_root {f} is a file, not a folder"]


# ------------------------------------------------------------------ 4. the generator's progress in a log
def test_the_generator_progress_is_lines_in_a_log():
    out = io.StringIO()  # not a terminal
    bar = progress_counter(40, out)
    assert isinstance(bar, LineCounter)
    for _ in range(40):
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 10
    assert lines[0] == "synthetic: 4/40 frames (10%)" and lines[-1] == "synthetic: 40/40 frames (100%)"


# ------------------------------------------------------------------ the commands' own options
def test_an_option_of_the_other_predict_mode_is_an_error_not_ignored(tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    assert cli.main(["predict", "--config", CONFIG, "--input", str(folder), "--output", str(tmp_path / "o"),
                     "--stack", str(tmp_path / "d.npy")]) == 2
    assert "--stack is the output of predict on the test set" in error_lines(capsys)[0]
    for extra in (["--output", str(tmp_path / "o")], ["--overwrite"], ["--no_video", "true"]):
        assert cli.main(["predict", "--config", CONFIG, *extra]) == 2
        assert f"{extra[0]} needs --input" in error_lines(capsys)[0]
    assert not (tmp_path / "o").exists()


def test_export_gt_needs_a_config_or_kitti_and_not_both(tmp_path, capsys):
    out = str(tmp_path / "gt.npz")
    assert cli.main(["export-gt", "--out", out]) == 2
    assert "export-gt needs --config CFG" in error_lines(capsys)[0]
    assert cli.main(["export-gt", "--data-root", str(tmp_path), "--out", out]) == 2
    assert "--data-root needs --split-file" in error_lines(capsys)[0]
    assert cli.main(["export-gt", "--config", CONFIG, "--data-root", str(tmp_path), "--split-file", "x.txt",
                     "--out", out]) == 2
    assert "not both" in error_lines(capsys)[0]
    assert not (tmp_path / "gt.npz").exists()


def test_a_value_the_parser_refuses_exits_with_status_2(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["export", "--config", CONFIG, "--output", "x.onnx", "--format", "tflite"])
    assert e.value.code == 2
    assert "Expected a typing.Literal['onnx', 'pt']. Got value: tflite" in capsys.readouterr().err
