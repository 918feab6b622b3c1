"""``predict --backend onnx`` (dcpi.predict.predict_onnx): the same depth maps as the eager
predict loop, within ONNX Runtime's float tolerance, on a tiny synthetic image folder; and a
clear error naming the missing package when onnxruntime (an optional dependency, in the
``export`` extra that ``dev`` and CI install) is absent."""
import importlib.util

import lightning as L
import numpy as np
import pytest
import torch

from dcpi.export import MissingDependency
from dcpi.predict import DepthWriter, MediaDataModule, predict_onnx, require_onnx_backend


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    from dcpi.data import synthetic

    out = tmp_path_factory.mktemp("ponnx") / "set"
    synthetic.generate(out, scenes=1, val_scenes=1, test_scenes=1, frames=3, height=48, width=160, progress=False)
    return out / "testing" / "color"


def _model():
    from dcpi.losses import LossConfig
    from dcpi.models import PoseNet, create_depth_net
    from dcpi.module import DCPIDepth

    torch.manual_seed(0)
    return DCPIDepth(create_depth_net("resnet18"), PoseNet(), loss=LossConfig(cgdc=False, dpc=False, bsca=False),
                     log_images_every_n_steps=0).eval()


def test_onnx_predict_equals_eager(folder, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    model = _model()
    eager_dir, onnx_dir = tmp_path / "eager", tmp_path / "onnx"
    writer = DepthWriter(str(eager_dir))
    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, callbacks=[writer], enable_progress_bar=False,
                        enable_model_summary=False)
    trainer.predict(model, datamodule=MediaDataModule(str(folder), 64, 192, batch_size=2), return_predictions=False)
    n = predict_onnx(model, MediaDataModule(str(folder), 64, 192, batch_size=2), DepthWriter(str(onnx_dir)),
                     onnx_path=tmp_path / "depth.onnx")
    files = sorted(eager_dir.glob("*.npy"))
    assert n == writer.count == len(files) == 3  # batches of 2 and 1: the dynamic batch
    assert (tmp_path / "depth.onnx").is_file()
    for f in files:
        want, got = np.load(f), np.load(onnx_dir / f.name)
        assert got.shape == want.shape == (48, 160) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
        assert (onnx_dir / f.with_suffix(".png").name).is_file()


def test_missing_onnxruntime_names_the_package(monkeypatch, folder, tmp_path):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    with pytest.raises(MissingDependency, match=r'onnxruntime.*pip install "onnxruntime>=1\.17"'):
        require_onnx_backend()
    with pytest.raises(MissingDependency, match="onnxruntime"):  # before anything is exported or written
        predict_onnx(_model(), MediaDataModule(str(folder), 64, 192), DepthWriter(str(tmp_path / "out")))
    assert not (tmp_path / "out").exists()
