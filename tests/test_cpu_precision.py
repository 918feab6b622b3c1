"""The networks' CPU precision and memory format (issue #40, ``dcpi.precision``): bf16 autocast for
the networks only, float32 for everything after them, channels_last, the unsupported-CPU error, and
the combination with ``compile``. Tiny images (64x96, B=2); bf16 is forced through our own seam
``dcpi.precision.cpu_supports_bf16`` where a test needs ``fit`` to accept it."""
import logging

import pytest
import torch

import dcpi.module as module_mod
from dcpi import precision
from dcpi.losses import LossConfig
from dcpi.models import PoseNet, create_depth_net, create_flow_net
from dcpi.module import DCPIDepth
from tests.analytic import make_scene

H, W = 64, 96


def _batch():
    s = make_scene(H=H, W=W, B=2)
    B = s["frames"].shape[0]
    return {"frames": s["frames"], "frames_aug": s["frames"].clone(), "K": s["K"],
            "frame_ids": torch.tensor([s["frame_ids"]] * B)}


def _model(seed=0, **kw):
    torch.manual_seed(seed)
    return DCPIDepth(create_depth_net("resnet18", pretrained=False), PoseNet(pretrained=False),
                     create_flow_net("opencv_dis", refine=True), log_images_every_n_steps=0, **kw).train()


def _record_outputs(model):
    """The dtypes the networks' own forward passes return (inside the autocast region)."""
    seen = {}

    def hook(name):
        def fn(mod, args, out):
            t = next(iter(out.values())) if isinstance(out, dict) else out
            seen.setdefault(name, t.dtype)
        return fn

    model.depth_net.register_forward_hook(hook("depth"))
    model.pose_net.register_forward_hook(hook("pose"))
    model.flow_net.refiner.head.register_forward_hook(hook("flow_refiner"))  # before "+ prior"
    return seen


def test_bf16_networks_inside_float32_objective_loss_masks_and_optimiser(monkeypatch):
    batch = _batch()
    handed = {}
    real = module_mod.dcpi_objective

    def spy(frames, frame_ids, disps, poses, K, cfg, flow=None, **kw):
        handed.update(disps={d.dtype for d in disps.values()}, poses={T.dtype for T in poses.values()},
                      flow=flow.dtype, frames=frames.dtype)
        return real(frames, frame_ids, disps, poses, K, cfg, flow=flow, **kw)

    monkeypatch.setattr(module_mod, "dcpi_objective", spy)  # our own name, not a dependency's
    model = _model(cpu_precision="bf16-mixed")
    seen = _record_outputs(model)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    out = model.compute_losses(batch, cpg_on=True, dpc_on=True)
    # the FlowNet runs in float32 under any autocast (issue #38: the release's RAFT is fp32; dcpi.models.FlowNet.forward)
    assert seen == {"depth": torch.bfloat16, "pose": torch.bfloat16, "flow_refiner": torch.float32}
    assert handed == {"disps": {torch.float32}, "poses": {torch.float32}, "flow": torch.float32,
                      "frames": torch.float32}
    assert out["loss"].dtype == torch.float32 and torch.isfinite(out["loss"])
    assert all(v.dtype == torch.float32 for v in out["terms"].values())
    assert {k for k, m in out["masks"].items() if m.dtype != torch.bool} == set()
    assert {"cgdc", "bsca"} <= set(out["masks"])
    assert all(m.dtype == torch.float32 for m in out["maps"].values() if torch.is_tensor(m))
    opt.zero_grad()
    out["loss"].backward()
    opt.step()
    params = [p for p in model.parameters() if p.requires_grad]
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in params if p.grad is not None)
    state = [t for s in opt.state.values() for t in s.values() if torch.is_tensor(t) and t.is_floating_point()]
    assert state and all(t.dtype == torch.float32 for t in state)
    # it is bf16 indeed: the loss differs from the float32 one of the same weights, a little
    ref = _model().compute_losses(batch, cpg_on=True, dpc_on=True)["loss"]
    assert out["loss"].item() != ref.item()
    assert abs(out["loss"].item() - ref.item()) < 0.05 * abs(ref.item())


def test_default_runs_no_autocast_and_no_casts(monkeypatch):
    """The default (``"32"``, contiguous) calls neither the autocast nor the casts: its bits are
    those of before (tests/test_fixed_seed_losses.py, test_loss_equality.py pin them)."""
    calls = []
    monkeypatch.setattr(precision, "to_float32", lambda x: calls.append("cast") or x)
    monkeypatch.setattr(precision, "image_format", lambda x, cl: calls.append("format") or x)
    model = _model()
    seen = _record_outputs(model)
    model.compute_losses(_batch(), cpg_on=True, dpc_on=True)
    assert calls == [] and set(seen.values()) == {torch.float32}
    assert model.hparams.cpu_precision == "32" and model.hparams.cpu_channels_last is False


def test_channels_last_gives_the_contiguous_losses():
    """Same weights, same batch: channels_last changes only the memory layout, so the loss terms
    agree with contiguous ones to float32 rounding (rtol 1e-4: oneDNN may sum in another order)."""
    batch = _batch()
    ref = _model().compute_losses(batch, cpg_on=True, dpc_on=True)
    model = _model(cpu_channels_last=True)
    model.setup("fit")
    assert model.depth_net.encoder.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    assert not model.depth_net.encoder.conv1.weight.is_contiguous()
    got = model.compute_losses(batch, cpg_on=True, dpc_on=True)
    for k, v in ref["terms"].items():
        torch.testing.assert_close(got["terms"][k], v, rtol=1e-4, atol=1e-6, msg=k)
    torch.testing.assert_close(got["loss"], ref["loss"], rtol=1e-4, atol=1e-6)
    model.teardown("fit")
    assert model.depth_net.encoder.conv1.weight.is_contiguous()


def test_unsupported_cpu_is_an_error_at_fit_start(monkeypatch):
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: False)
    model = _model(cpu_precision="bf16-mixed")
    for stage in ("test", "predict", "validate"):  # only fit uses the setting
        model.setup(stage)
    with pytest.raises(precision.UnsupportedPrecisionError, match=r"cpu_precision='bf16-mixed'.*avx512_bf16.*"
                       r"cpu_precision 32"):
        model.setup("fit")
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)
    model.setup("fit")  # a supporting CPU: accepted


def test_bf16_detection_reads_the_cpu_flags():
    assert precision.cpu_bf16_flags("flags\t\t: fpu sse2 avx2 fma\n") == set()
    assert precision.cpu_bf16_flags("flags : avx2 avx512f avx512_bf16 amx_tile\n") == {"avx512_bf16"}
    assert precision.cpu_bf16_flags("Features\t: fp asimd sve bf16 i8mm\n") == {"bf16"}
    assert precision.cpu_supports_bf16() == bool(precision.cpu_bf16_flags())


def test_settings_are_checked_at_construction():
    assert _model(cpu_precision=32).hparams.cpu_precision == "32"  # an unquoted YAML 32
    with pytest.raises(ValueError, match="cpu_precision must be one of"):
        _model(cpu_precision="bf16")
    with pytest.raises(TypeError, match="cpu_channels_last must be a bool"):
        _model(cpu_channels_last="yes")


def test_a_gpu_run_ignores_the_cpu_settings_with_a_warning(monkeypatch, caplog):
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: False)
    model = _model(cpu_precision="bf16-mixed", cpu_channels_last=True)
    monkeypatch.setattr(DCPIDepth, "fit_device", lambda self: "cuda")
    with caplog.at_level(logging.WARNING, logger="dcpi.module"):
        model.setup("fit")  # no CPU check, no conversion
    assert "apply on the CPU only: ignored on cuda" in caplog.text
    assert model.depth_net.encoder.conv1.weight.is_contiguous()
    assert isinstance(precision.network_autocast("bf16-mixed", "cuda"), type(precision.network_autocast("32", "cpu")))


def test_combines_with_compile_channels_last_first(monkeypatch):
    """All three options together: fit converts the memory format, then compiles (compile
    specialises on strides); here the compile calls are recorded, not run (tens of seconds)."""
    import dcpi.models.compile as comp

    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)
    calls = []
    monkeypatch.setattr(comp, "compile_networks", lambda m: calls.append(
        ("nets", m.depth_net.encoder.conv1.weight.is_contiguous(memory_format=torch.channels_last))))
    model = _model(compile=True, cpu_precision="bf16-mixed", cpu_channels_last=True)
    assert (model.hparams.compile, model.hparams.cpu_precision, model.hparams.cpu_channels_last) == (
        True, "bf16-mixed", True)
    model.setup("fit")
    assert calls == [("nets", True)]
    model.teardown("fit")
    assert model.depth_net.encoder.conv1.weight.is_contiguous()  # back to contiguous, still compiled once
    assert calls == [("nets", True)]


def test_a_short_fit_with_bf16_and_channels_last(monkeypatch, tmp_path):
    """Lightning's fit loop with both settings (bf16 forced): two steps, finite, float32 weights."""
    import lightning as L

    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)
    model = _model(cpu_precision="bf16-mixed", cpu_channels_last=True, loss=LossConfig(cgdc=False, dpc=False,
                                                                                     bsca=False))
    model.configure_callbacks = lambda: []
    batch = _batch()
    data = [{k: v[i] for k, v in batch.items()} for i in range(2)]
    loader = torch.utils.data.DataLoader(data, batch_size=2)
    trainer = L.Trainer(accelerator="cpu", max_steps=2, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                        default_root_dir=tmp_path)
    trainer.fit(model, train_dataloaders=loader)
    assert torch.isfinite(trainer.callback_metrics["train/loss"])
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert model.depth_net.encoder.conv1.weight.is_contiguous()  # teardown restored the format
