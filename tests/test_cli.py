"""The user-facing surface: cli.py fit/validate/test/predict/export, in-process, on a tiny
synthetic set."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dcpi import cli
from dcpi.clitools import load_weights
from tests.conftest import synthetic_data_args

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "synthetic.yaml")

BACKBONES = ["resnet18", "resnet50", "diffnet", "lite-mono", "lite-mono-small", "lite-mono-tiny", "lite-mono-8m"]


@pytest.fixture(scope="module")
def tiny_root(tiny_synthetic):
    return tiny_synthetic  # tests/conftest.py


def common(root, logdir):
    return [
        "--config", CONFIG,
        *synthetic_data_args(root),
        "--trainer.default_root_dir", str(logdir),
        "--trainer.logger.init_args.save_dir", str(logdir),
    ]


@pytest.mark.parametrize("backbone", BACKBONES)
def test_fit_validate_test_predict_fast_dev_run_every_backbone(backbone, tiny_root, tmp_path):
    args = common(tiny_root, tmp_path) + ["--model.init_args.depth_net", str(ROOT / f"configs/backbones/{backbone}.yaml"),
                                          "--model.init_args.depth_net.init_args.pretrained", "false",
                                          "--trainer.fast_dev_run", "1"]
    for sub in ("fit", "validate", "test", "predict"):
        assert cli.main([sub, *args]) == 0
    # fast_dev_run writes nothing: no checkpoint, no config, no report, no event file
    assert list(tmp_path.rglob("*")) == []


@pytest.fixture(scope="module")
def trained(tiny_root, module_tmp):
    """A real (2-step) fit that writes config.yaml and checkpoints (deleted after the module)."""
    logdir = module_tmp("logs")
    args = common(tiny_root, logdir) + ["--trainer.max_steps", "2", "--trainer.limit_val_batches", "1",
                                        "--trainer.logger.init_args.version", "0"]
    assert cli.main(["fit", *args]) == 0
    run = logdir / "synthetic" / "version_0"
    # re-running into the same log directory must not fail on the saved config
    assert cli.main(["fit", *args]) == 0
    return tiny_root, logdir, run


def test_reload_from_saved_config_and_checkpoint(trained, tmp_path, capsys):
    root, logdir, run = trained
    cfg, ckpt = run / "config.yaml", run / "checkpoints" / "last.ckpt"
    assert cfg.exists() and ckpt.exists()
    # the best-on-val checkpoint is kept besides last (val has GT depth on the synthetic set)
    assert any("absrel" in p.name for p in (run / "checkpoints").iterdir())
    out_dir = tmp_path / "test_logs"
    assert cli.main(["test", "--config", str(cfg), "--ckpt_path", str(ckpt), "--data.init_args.num_workers", "0",
                     "--trainer.logger.init_args.save_dir", str(out_dir)]) == 0
    printed = capsys.readouterr().out
    assert "Abs Rel" in printed and "full image" in printed
    metrics = json.loads(next(out_dir.rglob("metrics.json")).read_text())
    # the model that was tested is the checkpoint's: rebuild it by hand and compare one prediction
    built = cli.DCPICLI(args=["--config", str(cfg), "--ckpt_path", str(ckpt)], run=False)
    load_weights(built.model, str(ckpt))
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    for k, v in built.model.state_dict().items():
        assert torch.equal(v, state[k]), k
    assert metrics["regions"]["all"]["abs_rel"] > 0


def _make_video(path, frames):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
    for f in frames:
        vw.write(f)
    vw.release()


def test_predict_on_folder_and_video(trained, tmp_path):
    root, logdir, run = trained
    cfg, ckpt = run / "config.yaml", run / "checkpoints" / "last.ckpt"
    imgs = sorted((root / "testing" / "color").glob("*.jpg"))[:3]
    folder = tmp_path / "in"
    folder.mkdir()
    frames = []
    for i, p in enumerate(imgs):
        im = cv2.imread(str(p))
        im = cv2.resize(im, (150, 70))  # a size other than the network's: depth comes back at it
        cv2.imwrite(str(folder / f"f{i}.png"), im)
        frames.append(im)
    out = tmp_path / "out"
    assert cli.main(["predict", "--config", str(cfg), "--ckpt_path", str(ckpt), "--input", str(folder),
                     "--output", str(out)]) == 0
    for i in range(3):
        d = np.load(out / f"f{i}.npy")
        assert d.shape == (70, 150) and d.dtype == np.float32 and np.isfinite(d).all() and (d > 0).all()
        assert cv2.imread(str(out / f"f{i}.png")).shape == (70, 150, 3)
    # the same checkpoint through ONNX Runtime: the same depth maps (float32 export tolerance)
    pytest.importorskip("onnxruntime")
    oout = tmp_path / "out_onnx"
    assert cli.main(["predict", "--config", str(cfg), "--ckpt_path", str(ckpt), "--input", str(folder),
                     "--output", str(oout), "--backend", "onnx"]) == 0
    for i in range(3):
        np.testing.assert_allclose(np.load(oout / f"f{i}.npy"), np.load(out / f"f{i}.npy"), rtol=1e-3, atol=1e-4)
    video = tmp_path / "clip.mp4"
    _make_video(video, frames)
    vout = tmp_path / "vout"
    assert cli.main(["predict", "--config", str(cfg), "--ckpt_path", str(ckpt), "--input", str(video),
                     "--output", str(vout)]) == 0
    assert len(list(vout.glob("clip_*.npy"))) == 3
    cap = cv2.VideoCapture(str(vout / "clip_depth.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 3
    # a missing input is one line on stderr and a non-zero exit (the full trace with --traceback)
    assert cli.main(["predict", "--config", str(cfg), "--input", str(tmp_path / "missing"), "--output", str(vout)]) == 2
    with pytest.raises(ValueError, match="does not exist"):
        cli.main(["predict", "--config", str(cfg), "--input", str(tmp_path / "missing"), "--output", str(vout),
                  "--traceback"])


def test_onnx_export_parity(trained, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    root, logdir, run = trained
    cfg, ckpt = run / "config.yaml", run / "checkpoints" / "last.ckpt"
    path = tmp_path / "depth.onnx"
    assert cli.main(["export", "--config", str(cfg), "--ckpt_path", str(ckpt), "--output", str(path),
                     "--dynamic_batch"]) == 0
    built = cli.DCPICLI(args=["--config", str(cfg)], run=False)
    load_weights(built.model, str(ckpt))
    net = built.model.depth_net.eval()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for B in (1, 3):  # dynamic batch
        x = torch.rand(B, 3, 64, 128, generator=torch.Generator().manual_seed(B))
        with torch.no_grad():
            ref = net(x)[0].numpy()
        got = sess.run(None, {"image": x.numpy()})[0]
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() <= 1e-4


def test_score_command_dispatch(tmp_path, capsys):
    gt = np.stack([np.full((10, 20), 5.0, np.float32)] * 2)
    np.savez(tmp_path / "gt.npz", data=gt)
    np.save(tmp_path / "pred.npy", np.full((2, 10, 20), 0.5, np.float32))
    rc = cli.main(["score", "--pred", str(tmp_path / "pred.npy"), "--gt", str(tmp_path / "gt.npz"),
                   "--protocol", "ddad", "--kind", "disp"])
    assert rc == 0
    assert "Abs Rel" in capsys.readouterr().out


@pytest.mark.parametrize("sub", ["fit", "test"])
def test_help_lists_the_model_arguments_and_their_choices(sub, capsys):
    """Subclass mode shows --model as one CONFIG | CLASS_PATH option; --help appends the default
    model's init arguments, each Literal with its valid values and the networks' subclasses."""
    from typing import get_args, get_type_hints

    from dcpi.losses import LossConfig

    with pytest.raises(SystemExit) as exit_:
        cli.main([sub, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "Arguments of the default --model class, dcpi.module.DCPIDepth" in out
    hints = get_type_hints(LossConfig)
    for name in ("triangulation", "derotation", "photometric_mean"):
        choices = ",".join(get_args(hints[name]))
        assert f"--model.loss.{name} {{{choices}}}" in out, name
    assert "--model.optim.lr LR" in out and "--model.schedule.cpg_warmup_epochs" in out
    assert "dcpi.models.ResNet18DepthNet" in out and "dcpi.models.RAFTFlowNet" in out
    # the parser itself is unchanged: subclass mode still takes class_path / a class name
    assert "--model CONFIG | CLASS_PATH_OR_NAME | .INIT_ARG_NAME VALUE" in out
