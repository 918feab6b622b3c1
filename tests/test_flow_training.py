"""dcpi.flow.FlowTraining: the loss and metrics against hand computations, the flow nets and their
weights files, checkpoints, the synthetic flow set (kept apart from the depth set) and a short fit."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import lightning as L
import pytest
import torch

from dcpi.data.io import DatasetError
from dcpi.flow import (
    FlowMetrics,
    FlowOptimConfig,
    FlowTraining,
    RAFTLevelsFlowNet,
    SyntheticFlowDataModule,
    export_flow_weights,
    flow_metrics,
    flow_predictions,
    sequence_loss,
)
from dcpi.models import DISFlowNet, RAFTFlowNet
from dcpi.models.weights import StrictLoadError

ROOT = Path(__file__).resolve().parents[1]
FLOW_SET = dict(gen_seed=1, scenes=2, val_scenes=1, frames=5)


def _quiet_trainer(**kw) -> L.Trainer:
    return L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                     accelerator="cpu", devices=1, **kw)


# ------------------------------------------------------------------------------ loss, metrics
def test_sequence_loss_is_rafts_weighted_sum_over_valid_pixels():
    gt = torch.zeros(1, 2, 2, 2)
    gt[0, 0, 1, 1] = 500.0  # beyond max_flow: left out
    valid = torch.tensor([[[[True, True], [False, True]]]])  # 2 pixels count: (0,0), (0,1)
    p1 = torch.zeros(1, 2, 2, 2)
    p1[0, 0] = 1.0  # |du| = 1 on every pixel
    p2 = torch.zeros(1, 2, 2, 2)
    p2[0, 0, 0, 0], p2[0, 1, 0, 0] = 3.0, -4.0  # pixel (0,0): |du|+|dv| = 7, EPE 5; pixel (0,1): 0
    p2[0, :, 1, 0] = float("nan")  # an invalid pixel may hold anything
    # N = 2: gamma^1 * mean(1, 1) + gamma^0 * mean(7, 0)
    assert sequence_loss([p1, p2], gt, valid).item() == pytest.approx(0.8 * 1.0 + 3.5)
    assert sequence_loss([p2], gt, valid, norm="epe").item() == pytest.approx(2.5)
    assert sequence_loss([p1, p2], gt, valid, gamma=0.5, max_flow=1000.0).item() == pytest.approx(
        0.5 * (1 + 1 + 499) / 3 + (7 + 0 + 500) / 3)  # pixel (1,1) counts now: |1 - 500|, |0 - 500|
    p = torch.ones(1, 2, 2, 2, requires_grad=True)
    empty = sequence_loss([p], gt, torch.zeros_like(valid))
    empty.backward()
    assert empty.item() == 0.0 and torch.isfinite(p.grad).all()


def test_epe_and_fl_against_a_hand_computation():
    # four valid pixels: EPE 4 on |gt| 100 (not an outlier: < 5 %), EPE 4 on |gt| 10 (outlier),
    # EPE 2 on |gt| 0 (not: <= 3 px), EPE 5 on |gt| 0 (outlier); a fifth pixel is invalid
    gt = torch.zeros(1, 2, 1, 5)
    pred = torch.zeros(1, 2, 1, 5)
    gt[0, 0, 0, 0], pred[0, 0, 0, 0] = 100.0, 104.0
    gt[0, 1, 0, 1], pred[0, 1, 0, 1] = 10.0, 6.0
    pred[0, 0, 0, 2] = 2.0
    pred[0, 0, 0, 3], pred[0, 1, 0, 3] = 3.0, 4.0
    gt[0, 0, 0, 4] = float("nan")
    valid = torch.tensor([True, True, True, True, False]).view(1, 1, 1, 5)
    dynamic = torch.tensor([False, True, False, True, True]).view(1, 1, 1, 5)
    m = flow_metrics(pred, gt, valid, dynamic)
    assert m["epe_all"] == pytest.approx((4 + 4 + 2 + 5) / 4) and m["fl_all"] == pytest.approx(50.0)
    assert m["epe_static"] == pytest.approx(3.0) and m["fl_static"] == 0.0 and m["pixels_static"] == 2
    assert m["epe_dynamic"] == pytest.approx(4.5) and m["fl_dynamic"] == pytest.approx(100.0)
    none = flow_metrics(pred, gt, valid, torch.zeros_like(dynamic))
    assert none["pixels_dynamic"] == 0 and none["epe_dynamic"] == 0.0 and none["fl_dynamic"] == 0.0
    assert all(v == v for v in flow_metrics(pred, gt, torch.zeros_like(valid)).values())  # no NaN
    acc = FlowMetrics()
    acc.update(pred[..., :2], gt[..., :2], valid[..., :2], dynamic[..., :2])
    acc.update(pred[..., 2:], gt[..., 2:], valid[..., 2:], dynamic[..., 2:])
    assert acc.compute() == pytest.approx(m)  # pooled over pixels, as one batch


# -------------------------------------------------------------------------------- flow nets
def test_raft_levels_net_runs_at_64px_and_is_raftflownet_at_4_levels(tmp_path):
    torch.manual_seed(0)
    net = RAFTLevelsFlowNet(corr_levels=3, num_flow_updates=1).eval()
    x = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        seq = flow_predictions(net, *x, num_flow_updates=2)
    assert len(seq) == 2 and seq[-1].shape == (1, 2, 64, 96) and torch.isfinite(seq[-1]).all()
    with pytest.raises(ValueError, match="at least 64x64"):
        net(torch.rand(1, 3, 56, 96), torch.rand(1, 3, 56, 96))
    # RAFTFlowNet: every iteration, the last one equal to its own forward (image padded: 130 -> 136 px)
    raft = RAFTFlowNet("raft_small", weights=None, num_flow_updates=2).eval()
    y = torch.rand(1, 3, 128, 130), torch.rand(1, 3, 128, 130)
    with torch.no_grad():
        seq = flow_predictions(raft, *y)
        assert len(seq) == 2 and torch.equal(seq[-1], raft(*y))
        four = RAFTLevelsFlowNet(corr_levels=4, num_flow_updates=2)
        four.model.load_state_dict(raft.model.state_dict())
        assert torch.equal(four.eval()(*y), raft(*y))


def _perturbed(module: torch.nn.Module) -> torch.nn.Module:
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    return module


def test_weights_file_loads_strictly_into_the_flow_nets(tmp_path):
    # RAFT at 4 levels: the file is torchvision RAFT's state dict, RAFTFlowNet loads it strictly
    m = FlowTraining(RAFTLevelsFlowNet(corr_levels=4))  # built frozen (trainable=False): switched on
    assert m.flow_net.trainable and all(x.training for x in m.flow_net.modules())
    _perturbed(m.flow_net)
    path = m.save_flow_weights(tmp_path / "raft4.pth")
    sd = torch.load(path, weights_only=True)
    assert set(sd) == set(m.flow_net.model.state_dict())
    loaded = RAFTFlowNet("raft_small", weights=None, weights_path=str(path), strict_load=True)
    assert loaded.load_report.clean
    assert all(torch.equal(v, sd[k]) for k, v in loaded.model.state_dict().items())
    # 3 levels: its own class loads it strictly, RAFTFlowNet's 4-level network refuses it
    m3 = FlowTraining(RAFTLevelsFlowNet(corr_levels=3))
    p3 = m3.save_flow_weights(tmp_path / "raft3.pth")
    assert RAFTLevelsFlowNet(corr_levels=3, weights_path=str(p3)).load_report.clean
    with pytest.raises(StrictLoadError, match="convcorr1"):
        RAFTFlowNet("raft_small", weights=None, weights_path=str(p3), strict_load=True)
    # DIS + refiner: the refiner's keys, loaded strictly by DISFlowNet(refine=True)
    d = FlowTraining(DISFlowNet(refine=True))
    _perturbed(d.flow_net)
    pd = d.save_flow_weights(tmp_path / "dis.pth")
    dis = DISFlowNet(refine=True, weights_path=str(pd), strict_load=True)
    assert dis.load_report.clean and all(k.startswith("refiner.") for k in torch.load(pd, weights_only=True))
    assert all(torch.equal(a, b) for a, b in zip(dis.state_dict().values(), d.flow_net.state_dict().values(), strict=True))
    with pytest.raises(ValueError, match="no trainable"):
        FlowTraining(DISFlowNet())


# --------------------------------------------------------------------------- the flow set
@pytest.fixture(scope="module")
def flow_sets(tiny_synthetic, module_tmp):
    """(flow set, depth set): the session's tiny synthetic set as the depth set (seed 0) and a flow
    set of seed 1 generated for it."""
    root = module_tmp("flow_set") / "flow"
    dm = SyntheticFlowDataModule(str(root), str(tiny_synthetic), generate=True, num_workers=0, **FLOW_SET)
    dm.prepare_data()
    return root, tiny_synthetic


def _dm(flow_sets, **kw) -> SyntheticFlowDataModule:
    root, depth = flow_sets
    args = dict(FLOW_SET, num_workers=0, batch_size=2, val_batch_size=4)
    args.update(kw)
    return SyntheticFlowDataModule(str(root), str(depth), **args)


def test_synthetic_flow_set_is_made_for_its_depth_set(flow_sets):
    root, depth = flow_sets
    meta, dmeta = json.loads((root / "meta.json").read_text()), json.loads((depth / "meta.json").read_text())
    assert meta["purpose"] == "flow" and "purpose" not in dmeta and meta["seed"] == 1
    assert (meta["height"], meta["width"], meta["ext"]) == (dmeta["height"], dmeta["width"], dmeta["ext"])
    assert meta["test_scenes"] == 0 and meta["val"] == ["val_000"]
    from dcpi.data.synthetic import is_generated

    kw = dict(scenes=2, val_scenes=1, test_scenes=0, frames=5, height=64, width=128, seed=1)
    assert is_generated(root, **kw, purpose="flow") and not is_generated(root, **kw)
    dm = _dm(flow_sets)
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 2 * 4 and len(dm.datasets["val"]) == 4
    b = next(iter(dm.val_dataloader()))
    assert b["img_t"].shape == (4, 3, 64, 128) and b["flow_gt"].shape == (4, 2, 64, 128)
    assert b["name"][0] == "val_000/000000" and b["valid"].dtype == torch.bool and not b["valid"].all()  # sky out
    import numpy as np

    assert torch.equal(b["flow_gt"][0], torch.from_numpy(np.load(root / "training" / "val_000" / "flow" / "000000.npy")))
    dm.setup("test")
    assert {p.img_t.parent for p in dm.datasets["test"].pairs} == {depth / "training" / "val_000"}


def test_a_flow_set_sharing_seed_or_scenes_with_the_depth_set_is_refused(flow_sets, tmp_path):
    root, depth = flow_sets
    # the seed of the depth set: refused before anything is generated
    with pytest.raises(DatasetError, match="seed 0") as e:
        SyntheticFlowDataModule(str(tmp_path / "new"), str(depth), generate=True, **dict(FLOW_SET, gen_seed=0)).prepare_data()
    assert str(depth / "meta.json") in str(e.value) and not (tmp_path / "new").exists()
    # an existing set whose meta.json records the depth set's seed (both files named)
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    meta = json.loads((copy / "meta.json").read_text())
    (copy / "meta.json").write_text(json.dumps({**meta, "seed": 0}))
    with pytest.raises(DatasetError) as e:
        SyntheticFlowDataModule(str(copy), str(depth), **dict(FLOW_SET, gen_seed=0)).setup("fit")
    assert str(copy / "meta.json") in str(e.value) and str(depth / "meta.json") in str(e.value)
    # one of the depth set's scenes under another seed (the same camera draws): refused by name
    dmeta = json.loads((depth / "meta.json").read_text())
    stats = dict(meta["scene_stats"], train_001=dmeta["scene_stats"]["val_000"])
    (copy / "meta.json").write_text(json.dumps({**meta, "scene_stats": stats}))
    with pytest.raises(DatasetError, match="shares 1 scene") as e:
        SyntheticFlowDataModule(str(copy), str(depth), **FLOW_SET).setup("fit")
    assert "train_001 = val_000" in str(e.value) and str(depth / "meta.json") in str(e.value)
    # a depth set (purpose depth) is no flow set
    with pytest.raises(DatasetError, match="not for flow training"):
        SyntheticFlowDataModule(str(depth), str(root), **dict(FLOW_SET, gen_seed=0)).setup("fit")
    # other generation parameters than the existing set's
    with pytest.raises(DatasetError, match="frames=5"):
        SyntheticFlowDataModule(str(root), str(depth), **dict(FLOW_SET, frames=6)).setup("fit")
    with pytest.raises(DatasetError, match="depth_root"):
        SyntheticFlowDataModule(str(tmp_path / "x"), str(tmp_path / "no_depth"), generate=True).prepare_data()


# ----------------------------------------------------------------------- checkpoint and fit
def _fit_and_save(module: FlowTraining, flow_sets, tmp_path: Path, steps: int, **trainer) -> Path:
    t = _quiet_trainer(max_steps=steps, limit_val_batches=0, num_sanity_val_steps=0, default_root_dir=str(tmp_path),
                       **trainer)
    t.fit(module, datamodule=_dm(flow_sets))
    t.save_checkpoint(tmp_path / "m.ckpt")
    return tmp_path / "m.ckpt"


def test_checkpoint_reloads_by_itself_and_exports_the_weights_file(flow_sets, tmp_path):
    torch.manual_seed(0)
    m = FlowTraining(DISFlowNet(refine=True), optim=FlowOptimConfig(lr=1e-2))
    ckpt = _fit_and_save(m, flow_sets, tmp_path, 2)
    assert torch.load(ckpt, weights_only=True)["hyper_parameters"]["flow_net"] == {
        "class_path": "dcpi.models.flow.DISFlowNet", "init_args": {"preset": "medium", "refine": True, "weights_path": None}}
    back = FlowTraining.load_from_checkpoint(str(ckpt), map_location="cpu", weights_only=True)
    assert back.hparams["flow_net"] == m.hparams["flow_net"] and back.hparams["optim"]["lr"] == 1e-2
    sd = m.flow_state_dict()
    assert any(v.abs().sum() > 0 for k, v in sd.items() if k.startswith("refiner.head"))  # trained off its zero init
    assert all(torch.equal(v, sd[k]) for k, v in back.flow_state_dict().items())
    out = export_flow_weights(ckpt, tmp_path / "w" / "flow.pth")
    net = DISFlowNet(refine=True, weights_path=str(out), strict_load=True)
    x = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        assert torch.equal(net.eval()(*x), m.flow_net.eval()(*x))
    # a config given as a dict keeps its class and drops its weight sources in the checkpoint
    f = FlowTraining({"class_path": "dcpi.models.DISFlowNet", "init_args": {"refine": True, "weights_path": str(out)}})
    assert f.hparams["flow_net"]["init_args"] == {"refine": True, "weights_path": None}
    assert isinstance(f.flow_net, DISFlowNet) and f.flow_net.trainable and f.flow_net.load_report.clean


@pytest.mark.slow
def test_a_short_fit_lowers_the_validation_epe_and_its_checkpoint_ships_the_prior(flow_sets, tmp_path):
    """raft_small (3 levels, random init) trained 24 steps on the tiny flow set: the EPE of the
    validation scene falls to under 60 % of the untrained net's (measured with seeds 0, 1, 2: 2.3 -> 1.0,
    10.5 -> 1.0, 3.8 -> 1.3 px); the
    checkpoint rebuilds the module by itself and its weights file gives the trained net's flow."""
    L.seed_everything(0)
    dm = _dm(flow_sets)
    m = FlowTraining(RAFTLevelsFlowNet(corr_levels=3, num_flow_updates=4), optim=FlowOptimConfig(lr=1e-3, pct_start=0.2),
                     train_flow_updates=4)
    ev = _quiet_trainer()
    before = ev.validate(m, datamodule=dm, verbose=False)[0]
    ckpt = _fit_and_save(m, flow_sets, tmp_path, 24, gradient_clip_val=1.0)
    after = ev.validate(m, datamodule=dm, verbose=False)[0]
    assert after["val/epe"] < 0.6 * before["val/epe"], (before, after)
    assert after["val/pixels_dynamic"] > 0 and after["val/epe_static"] < before["val/epe_static"]
    test = ev.test(m, datamodule=dm, verbose=False)[0]
    assert all(v == v for v in test.values()) and test["test/pixels_all"] > 0
    back = FlowTraining.load_from_checkpoint(str(ckpt), map_location="cpu", weights_only=True)
    assert back.hparams["flow_net"] == {"class_path": "dcpi.flow.nets.RAFTLevelsFlowNet", "init_args": {
        "variant": "raft_small", "corr_levels": 3, "corr_radius": 3, "num_flow_updates": 4, "freeze_bn": True,
        "weights_path": None}}
    prior = RAFTLevelsFlowNet(corr_levels=3, num_flow_updates=4, weights_path=str(export_flow_weights(ckpt, tmp_path / "p.pth")))
    b = next(iter(dm.val_dataloader()))
    with torch.no_grad():
        assert torch.equal(prior.eval()(b["img_t"], b["img_s"]), m.flow_net.eval()(b["img_t"], b["img_s"]))


def test_the_flow_config_parses_as_lightningcli_arguments(capsys):
    from lightning.pytorch.cli import LightningCLI

    with pytest.raises(SystemExit) as e:
        LightningCLI(L.LightningModule, L.LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                     run=False, args=["--config", str(ROOT / "configs" / "flow" / "synthetic.yaml"), "--print_config"])
    assert e.value.code in (0, None)
    import yaml

    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["model"]["class_path"] == "dcpi.flow.FlowTraining"
    assert cfg["model"]["init_args"]["flow_net"]["init_args"]["corr_levels"] == 3
    assert cfg["data"]["class_path"] == "dcpi.flow.SyntheticFlowDataModule"


def test_the_flow_job_runs_through_the_cli(flow_sets, tmp_path, capsys):
    """`python cli.py fit --config configs/flow/synthetic.yaml`, then `test` from the run's saved
    config and checkpoint (reduced: 2 steps of 2 RAFT iterations on the tiny sets); the best
    checkpoint follows val/epe, and the test reports EPE and Fl on the three regions."""
    from dcpi import cli

    root, depth = flow_sets
    logs = tmp_path / "logs"
    data = ["--data.init_args.data_root", str(root), "--data.init_args.depth_root", str(depth),
            *[a for k, v in FLOW_SET.items() for a in (f"--data.init_args.{k}", str(v))],
            "--data.init_args.num_workers", "0", "--data.init_args.batch_size", "2"]
    assert cli.main(["fit", "--config", str(ROOT / "configs" / "flow" / "synthetic.yaml"), *data,
                     "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1",
                     "--trainer.logger.init_args.save_dir", str(logs), "--model.init_args.train_flow_updates", "2",
                     "--model.init_args.eval_flow_updates", "2"]) == 0
    run = logs / "flow_synthetic" / "version_0"
    best = [p.name for p in (run / "checkpoints").glob("*.ckpt") if p.name != "last.ckpt"]
    assert len(best) == 1 and "epe" in best[0], best
    capsys.readouterr()
    assert cli.main(["test", "--config", str(run / "config.yaml"), "--ckpt_path", "best"]) == 0
    out = capsys.readouterr().out
    for key in ("test/epe_all", "test/epe_static", "test/epe_dynamic", "test/fl_all"):
        assert key in out, out


def test_a_flow_set_is_not_taken_as_a_depth_set(flow_sets):
    from dcpi.data import DatasetError, SyntheticDataModule

    root, _ = flow_sets
    dm = SyntheticDataModule(str(root), scenes=FLOW_SET["scenes"], val_scenes=FLOW_SET["val_scenes"], test_scenes=0,
                             frames=FLOW_SET["frames"], gen_seed=FLOW_SET["gen_seed"], num_workers=0)
    with pytest.raises(DatasetError, match=r"meta\.json.*purpose=flow.*purpose=depth"):
        dm.prepare_data()
