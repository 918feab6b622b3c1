"""dcpi.flow.module, FlowTraining: its checkpoints (they rebuild the module by themselves and export the
weights file), a short fit that lowers the validation EPE, and the flow job through the CLI (the name
tests/test_first_hour.py cites for that job)."""
from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch

from dcpi.flow import FlowOptimConfig, FlowTraining, RAFTLevelsFlowNet, export_flow_weights
from dcpi.models import DISFlowNet
from tests.flowsets import FLOW_SET, flow_dm

ROOT = Path(__file__).resolve().parents[1]


def _quiet_trainer(**kw) -> L.Trainer:
    return L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                     accelerator="cpu", devices=1, **kw)


def _fit_and_save(module: FlowTraining, flow_sets, tmp_path: Path, steps: int, **trainer) -> Path:
    t = _quiet_trainer(max_steps=steps, limit_val_batches=0, num_sanity_val_steps=0, default_root_dir=str(tmp_path),
                       **trainer)
    t.fit(module, datamodule=flow_dm(flow_sets))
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
    dm = flow_dm(flow_sets)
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
        "variant": "raft_small", "corr_levels": 3, "corr_radius": 3, "num_flow_updates": 4, "input_scale": 1.0,
        "freeze_bn": True,
        "weights_path": None}}
    prior = RAFTLevelsFlowNet(corr_levels=3, num_flow_updates=4, weights_path=str(export_flow_weights(ckpt, tmp_path / "p.pth")))
    b = next(iter(dm.val_dataloader()))
    with torch.no_grad():
        assert torch.equal(prior.eval()(b["img_t"], b["img_s"]), m.flow_net.eval()(b["img_t"], b["img_s"]))


class _Trainer:
    """What FlowCurve reads of a trainer."""

    def __init__(self, log_dir, step: int, metrics: dict, sanity: bool = False) -> None:
        self.log_dir, self.default_root_dir, self.global_step = str(log_dir), None, step
        self.callback_metrics = {k: torch.tensor(v) for k, v in metrics.items()}
        self.sanity_checking, self.is_global_zero = sanity, True


def test_flow_curve_writes_a_row_per_validation_and_a_resumed_run_replaces_the_later_rows(tmp_path):
    from dcpi.flow import FlowCurve

    def val(cb, step, epe, sanity=False):
        cb.on_validation_end(_Trainer(tmp_path, step, {"val/epe": epe, "val/epe_all": epe, "val/epe_static": epe / 2,
                                                       "val/pixels_all": 100.0, "train/loss": 1.0}, sanity), None)

    cb = FlowCurve()
    val(cb, 0, 9.0, sanity=True)  # the sanity check writes nothing
    assert not (tmp_path / "flow_curve.csv").exists()
    for step, epe in ((10, 4.0), (20, 3.0), (30, 2.5)):
        val(cb, step, epe)
    rows = FlowCurve.read(tmp_path / "flow_curve.csv")
    assert [(r["step"], r["epe_all"], r["epe_static"]) for r in rows] == [(10, 4.0, 2.0), (20, 3.0, 1.5), (30, 2.5, 1.25)]
    assert set(rows[0]) == {"step", "epe_all", "epe_static"} and (tmp_path / "flow_curve.png").stat().st_size > 0
    val(FlowCurve(), 20, 2.0)  # resumed from step 20's checkpoint: the rows from 20 on are this run's
    assert [(r["step"], r["epe_all"]) for r in FlowCurve.read(tmp_path / "flow_curve.csv")] == [(10, 4.0), (20, 2.0)]
    (tmp_path / "bad.csv").write_text("step,epe_all\n1,abc\n")
    with pytest.raises(ValueError, match="bad.csv"):
        FlowCurve.read(tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="y_max"):
        FlowCurve(y_max=0)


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
    curve = (run / "flow_curve.csv").read_text().splitlines()  # the config's FlowCurve: one validation, one row
    assert curve[0].startswith("step,epe_static,epe_all,epe_dynamic") and len(curve) == 2 and (run / "flow_curve.png").is_file()
    best = [p.name for p in (run / "checkpoints").glob("*.ckpt") if p.name != "last.ckpt"]
    assert len(best) == 1 and "epe" in best[0], best
    capsys.readouterr()
    assert cli.main(["test", "--config", str(run / "config.yaml"), "--ckpt_path", "best"]) == 0
    out = capsys.readouterr().out
    for key in ("test/epe_all", "test/epe_static", "test/epe_dynamic", "test/fl_all"):
        assert key in out, out
