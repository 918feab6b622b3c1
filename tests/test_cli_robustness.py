"""Bad input at the command line (issue 18, CLI side): errors of the project's own types end in
one line, no user file is overwritten, nothing is silently ignored or scored as a result."""
from __future__ import annotations

import errno
import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dcpi import cli, settings
from dcpi.clitools import join_negative_numbers, one_line
from tests.conftest import synthetic_data_args

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "synthetic.yaml")


@pytest.fixture(scope="module")
def tiny_root(tiny_synthetic):
    return tiny_synthetic  # tests/conftest.py


def data_args(root):
    return synthetic_data_args(root)


@pytest.fixture(scope="module")
def run(tiny_root, module_tmp):
    """A 1-step fit: config.yaml, a weights-only best and a complete last.ckpt (deleted after the module)."""
    logs = module_tmp("logs")
    assert cli.main(["fit", "--config", CONFIG, *data_args(tiny_root), "--trainer.max_steps", "1",
                     "--trainer.limit_val_batches", "1", "--trainer.logger.init_args.save_dir", str(logs),
                     "--test_after_fit", "false"]) == 0
    r = logs / "synthetic" / "version_0"
    best = next(p for p in (r / "checkpoints").glob("*.ckpt") if p.name != "last.ckpt")
    return {"dir": r, "cfg": str(r / "config.yaml"), "last": str(r / "checkpoints" / "last.ckpt"), "best": str(best)}


def one_error_line(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    errors = [ln for ln in err if ln.startswith("error: ")]
    assert len(errors) == 1, err
    assert not any("Traceback" in ln for ln in err), err
    return errors[0]


def digest(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


# ------------------------------------------------------------------ errors end short
def test_dataset_error_is_one_line_with_the_full_trace_on_request(tmp_path, capsys, monkeypatch):
    missing = tmp_path / "no_such_set"
    args = ["fit", "--config", CONFIG, *data_args(missing), "--trainer.logger.init_args.save_dir", str(tmp_path)]
    assert cli.main(args) == 2
    line = one_error_line(capsys)
    assert str(missing) in line and "--traceback" in line
    from dcpi.data.io import DatasetError

    with pytest.raises(DatasetError):
        cli.main([*args, "--traceback"])
    # DCPI_DEBUG=1 is the setting debug (read once per process by dcpi.settings)
    assert settings.from_env({"DCPI_DEBUG": "1"}).debug
    with settings.overridden(debug=True), pytest.raises(DatasetError):
        cli.main(args)


def test_a_worker_traceback_is_reduced_to_its_message():
    from dcpi.data.io import DatasetError

    e = DatasetError("Caught DatasetError in DataLoader worker process 0.\nOriginal Traceback (most recent call "
                     "last):\n  File \"x.py\", line 1, in f\ndcpi.data.io.DatasetError: corrupt image /d/a.jpg\n")
    assert one_line(e) == "corrupt image /d/a.jpg"


# ------------------------------------------------------------------ predict never overwrites
def _images(folder: Path, names):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in names:
        cv2.imwrite(str(folder / n), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    return folder


def test_predict_into_its_own_input_folder_is_refused_before_anything_is_written(tmp_path, capsys):
    folder = _images(tmp_path / "in", ["a.png", "b.jpg"])
    before = digest(folder)
    assert cli.main(["predict", "--config", CONFIG, "--input", str(folder), "--output", str(folder)]) == 2
    line = one_error_line(capsys)
    assert "would overwrite the input" in line and "a.png" in line
    assert digest(folder) == before
    # a single image whose folder is the output
    assert cli.main(["predict", "--config", CONFIG, "--input", str(folder / "a.png"), "--output", str(folder)]) == 2
    assert digest(folder) == before


def test_output_names_never_collide():
    from dcpi.predict import output_names

    files = [Path(n) for n in ("frame.jpg", "frame.png", "other.png", "x.JPG", "x.jpg")]
    names = output_names(files)
    assert names[:3] == ["frame_jpg", "frame_png", "other"]
    assert len({n.lower() for n in names}) == len(names)


def test_two_inputs_with_one_stem_keep_both_predictions(run, tmp_path):
    folder = _images(tmp_path / "in", ["frame.jpg", "frame.png"])
    out = tmp_path / "out"
    assert cli.main(["predict", "--config", run["cfg"], "--ckpt_path", run["last"], "--input", str(folder),
                     "--output", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["frame_jpg.npy", "frame_jpg.png", "frame_png.npy", "frame_png.png"]


# ------------------------------------------------------------------ nothing scored as a result
@pytest.mark.parametrize("key", ["max_epochs", "max_steps", "limit_train_batches"])
def test_a_zero_training_budget_is_refused(key, tiny_root, tmp_path, capsys):
    assert cli.main(["fit", "--config", CONFIG, *data_args(tiny_root), f"--trainer.{key}", "0",
                     "--trainer.logger.init_args.save_dir", str(tmp_path / "logs"),
                     "--trainer.default_root_dir", str(tmp_path / "root")]) == 2
    assert f"trainer.{key} is 0" in one_error_line(capsys)
    assert not list(tmp_path.rglob("metrics*"))
    assert not (tmp_path / "logs").exists()


def test_test_without_a_checkpoint_is_refused(tiny_root, tmp_path, capsys):
    assert cli.main(["test", "--config", CONFIG, *data_args(tiny_root),
                     "--trainer.logger.init_args.save_dir", str(tmp_path)]) == 2
    assert "test needs --ckpt_path" in one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_ckpt_path_best_without_any_run_says_where_it_looked(tmp_path, capsys):
    assert cli.main(["test", "--config", CONFIG, "--ckpt_path", "best",
                     "--trainer.logger.init_args.save_dir", str(tmp_path)]) == 2
    line = one_error_line(capsys)
    assert "no best checkpoint under" in line and str(tmp_path) in line


# ------------------------------------------------------------------ --ckpt_path and typed model arguments
def test_typed_model_arguments_win_over_the_checkpoint(run, tiny_root, tmp_path, capsys):
    out = tmp_path / "t"
    assert cli.main(["test", "--config", run["cfg"], "--ckpt_path", run["best"], *data_args(tiny_root),
                     "--trainer.logger.init_args.save_dir", str(out),
                     "--model.init_args.eval_protocol", "ddad"]) == 0
    assert "model.init_args.eval_protocol='ddad' (checkpoint: None)" in capsys.readouterr().err
    assert json.loads(next(out.rglob("metrics.json")).read_text())["protocol"] == "ddad"


def test_a_checkpoint_of_another_backbone_gets_our_mismatch_message(run, capsys):
    assert cli.main(["test", "--config", run["cfg"], "--ckpt_path", run["best"],
                     "--model.init_args.depth_net", str(ROOT / "configs" / "backbones" / "lite-mono-tiny.yaml")]) == 2
    line = one_error_line(capsys)
    assert f"checkpoint {run['best']} does not fit the configured model" in line
    assert "depth_net: ResNet18DepthNet in the checkpoint, LiteMono configured" in line
    assert "set on the command line: --model.init_args.depth_net" in line


def test_files_that_are_not_checkpoints_name_the_file(tmp_path, capsys):
    text = tmp_path / "notes.ckpt"
    text.write_text("not a checkpoint")
    plain = tmp_path / "weights.ckpt"
    torch.save({"encoder.weight": torch.zeros(2)}, plain)
    for path, why in ((text, "is not a PyTorch checkpoint"), (plain, "has no 'state_dict'"),
                      (tmp_path / "missing.ckpt", "does not exist")):
        for sub in ("test", "validate", "predict"):
            assert cli.main([sub, "--config", CONFIG, "--ckpt_path", str(path)]) == 2
            line = one_error_line(capsys)
            assert str(path) in line and why in line, line
        folder = _images(tmp_path / "img", ["a.png"])
        assert cli.main(["predict", "--config", CONFIG, "--ckpt_path", str(path), "--input", str(folder),
                         "--output", str(tmp_path / "o")]) == 2
        assert why in one_error_line(capsys)


def test_a_checkpoint_whose_hyper_parameters_this_version_lacks_names_the_file(run, tmp_path, capsys):
    ckpt = torch.load(run["best"], map_location="cpu", weights_only=False)
    ckpt["hyper_parameters"]["an_argument_of_another_version"] = 1
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    assert cli.main(["test", "--config", run["cfg"], "--ckpt_path", str(old)]) == 2
    line = one_error_line(capsys)
    assert f"the hyper-parameters in {old} do not fit" in line and "an_argument_of_another_version" in line


def test_the_weights_only_best_cannot_resume_training(run, tiny_root, tmp_path, capsys):
    assert cli.main(["fit", "--config", run["cfg"], "--ckpt_path", run["best"], *data_args(tiny_root),
                     "--trainer.logger.init_args.save_dir", str(tmp_path)]) == 2
    assert "holds the weights only" in one_error_line(capsys)


# ------------------------------------------------------------------ output paths
def test_output_paths_that_are_files_name_the_file(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("x")
    assert cli.main(["fit", "--config", CONFIG, "--trainer.logger.init_args.save_dir", str(f)]) == 2
    assert "trainer.logger.init_args.save_dir" in (line := one_error_line(capsys)) and str(f) in line
    assert cli.main(["fit", "--config", CONFIG, "--trainer.default_root_dir", str(f / "sub")]) == 2
    assert "trainer.default_root_dir" in one_error_line(capsys)
    folder = _images(tmp_path / "in", ["a.png"])
    assert cli.main(["predict", "--config", CONFIG, "--input", str(folder), "--output", str(f)]) == 2
    assert "is a file" in one_error_line(capsys)
    assert cli.main(["predict", "--config", CONFIG, "--stack", str(tmp_path)]) == 2
    assert "--stack" in one_error_line(capsys)
    assert cli.main(["export", "--config", CONFIG, "--format", "pt", "--output", str(f)]) == 2
    assert str(f) in one_error_line(capsys)
    assert cli.main(["score", "--pred", "p.npy", "--gt", "g.npz", "--out-dir", str(f)]) == 2
    assert "--out-dir" in one_error_line(capsys)
    assert f.read_text() == "x"


def test_a_full_disk_while_writing_a_checkpoint_is_one_clear_line(tiny_root, tmp_path, capsys, monkeypatch):
    """The write fails half way (a truncated file, then ENOSPC): one line naming the file, no
    truncated checkpoint left, and the previous last.ckpt of the run unchanged."""
    from lightning.pytorch.plugins import TorchCheckpointIO  # public API (its private helpers move between releases)

    def full(self, checkpoint, path, storage_options=None):
        Path(path).write_bytes(b"truncated")
        raise OSError(errno.ENOSPC, "No space left on device")

    ck = tmp_path / "synthetic" / "version_0" / "checkpoints"
    ck.mkdir(parents=True)
    (ck / "last.ckpt").write_bytes(b"the previous state")
    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", full)
    assert cli.main(["fit", "--config", CONFIG, *data_args(tiny_root), "--trainer.max_steps", "1",
                     "--trainer.limit_val_batches", "1", "--trainer.logger.init_args.save_dir", str(tmp_path),
                     "--trainer.logger.init_args.version", "0", "--test_after_fit", "false"]) == 2
    line = one_error_line(capsys)
    assert "cannot write the checkpoint" in line and str(ck) in line and "no space left on device" in line
    assert sorted(p.name for p in ck.iterdir()) == ["last.ckpt"]
    assert (ck / "last.ckpt").read_bytes() == b"the previous state"


# ------------------------------------------------------------------ the command line itself
def test_negative_numbers_after_a_space(capsys):
    assert join_negative_numbers(["--a", "-1e-3", "--b", "-1", "-x", "-2", "--c=-3", "--d", "-inf", "--e", "x"]) == \
        ["--a=-1e-3", "--b=-1", "-x", "-2", "--c=-3", "--d=-inf", "--e", "x"]
    with pytest.raises(SystemExit):
        cli.main(["fit", "--config", CONFIG, "--model.init_args.loss.cpg_weight", "-1e-3", "--trainer.max_epochs", "-1",
                  "--print_config"])
    printed = capsys.readouterr().out
    assert "cpg_weight: -0.001" in printed and "max_epochs: -1" in printed
    assert cli.main(["predict", "--config", CONFIG, "--input", "x", "--batch_size", "-1"]) == 2
    assert "--batch_size must be >= 1, got -1" in one_error_line(capsys)


# ------------------------------------------------------------------ the data check
def test_check_reports_every_problem_of_the_data(tiny_root, tmp_path, capsys):
    import shutil

    assert cli.main(["check", "--config", CONFIG, *data_args(tiny_root)]) == 0
    assert "check: no problem found" in capsys.readouterr().out
    bad = tmp_path / "bad"
    shutil.copytree(tiny_root, bad)
    # two corrupt frames (not the first one, which also gives the training resolution) and a
    # missing test GT map: all three are reported, not only the first
    images = sorted((bad / "training").rglob("*.jpg"))[2:4]
    for img in images:
        img.write_bytes(b"not an image")
    gt = sorted((bad / "testing" / "depth").glob("*.npy"))[1]
    gt.unlink()
    assert cli.main(["check", "--config", CONFIG, *data_args(bad)]) == 1
    cap = capsys.readouterr()
    for path in (*images, gt):
        assert str(path.relative_to(bad)) in cap.out, cap.out
    assert re.search(r"check: [3-9] error\(s\)", cap.err), cap.err
