"""dcpi.experiments.runs: units built from config files + dotted overrides by the CLI's parser."""
import dataclasses
from pathlib import Path

import pytest
import torch

from dcpi.experiments import runs
from dcpi.losses import LossConfig

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "configs" / "synthetic.yaml")
ROW = lambda name: str(ROOT / "configs" / "ablation" / f"{name}.yaml")  # noqa: E731


def tiny(root) -> list[str]:
    """Dotted overrides that point configs/synthetic.yaml at the tests' tiny set."""
    return [f"data.init_args.data_root={root}", "data.init_args.num_workers=0", "data.init_args.batch_size=2",
            "data.init_args.height=null", "data.init_args.width=null", "data.init_args.texture_contrast=null"]


def test_cli_args_take_dotted_overrides_and_name_a_bad_one(tmp_path):
    assert runs.cli_args([SYNTHETIC], ["model.init_args.loss.cgdc=false", "--seed_everything=3"]) == [
        f"--config={SYNTHETIC}", "--model.init_args.loss.cgdc=false", "--seed_everything=3"]
    with pytest.raises(ValueError, match="'cgdc false'"):
        runs.cli_args([SYNTHETIC], ["cgdc false"])
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        runs.cli_args([tmp_path / "nope.yaml"])


def test_a_row_and_overrides_reach_the_model(tiny_synthetic):
    unit = runs.build([SYNTHETIC, ROW("cgdc")], [*tiny(tiny_synthetic), "model.init_args.loss.cgdc_outlier=3.5"])
    loss = unit.model.loss_cfg
    assert (loss.cgdc, loss.dpc, loss.bsca, loss.cgdc_outlier) == (True, False, True, 3.5)
    assert unit.trainer.logger is None and not unit.trainer.checkpoint_callbacks  # a quiet trainer
    cfg = unit.config
    assert runs.lookup(cfg, "model.init_args.loss.cgdc_outlier") == 3.5 and not runs.is_pcg_only(cfg)
    with pytest.raises(KeyError, match="model.init_args.nope"):
        runs.lookup(cfg, "model.init_args.nope")
    # the resolved config holds every LossConfig field: a changed default changes the key
    assert set(cfg["model"]["init_args"]["loss"]) == {f.name for f in dataclasses.fields(LossConfig)}
    keyed = runs.key_config(cfg)
    assert "num_workers" not in keyed["data"]["init_args"] and "default_root_dir" not in keyed["trainer"]
    assert "config" not in keyed and "__path__" not in keyed["model"]["init_args"]["flow_net"]  # where the files are
    assert keyed["data"]["init_args"]["data_root"] == str(tiny_synthetic)
    assert cfg["data"]["init_args"]["num_workers"] == 0  # key_config copies
    base = runs.build([SYNTHETIC, ROW("baseline")], tiny(tiny_synthetic))
    # one epoch is the training loader's length (the tiny set's: one batch of 2), under limit_train_batches (50)
    assert runs.is_pcg_only(base.config) and runs.train_batches(base) == len(base.datamodule.train_dataloader()) == 1


def test_plan_steps_spans_whole_epochs_and_its_key_is_the_built_units(tiny_synthetic):
    plan = runs.plan_steps([SYNTHETIC, ROW("baseline")], [*tiny(tiny_synthetic), "trainer.limit_train_batches=0.5"],
                           steps=3, anneal=True)
    assert plan.per_epoch == 1
    unit = plan.build()
    assert (unit.trainer.max_steps, unit.trainer.max_epochs) == (3, 3)
    assert unit.model.optim_cfg.lr_cycle_epochs == 3
    assert runs.key_config(unit.config) == plan.key_config
    with pytest.raises(ValueError, match="steps"):
        runs.plan_steps([SYNTHETIC], [], steps=0)


def test_net_weights_from_a_checkpoint_or_a_weights_file(tmp_path):
    class M(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.depth_net, self.pose_net = torch.nn.Linear(2, 2), torch.nn.Linear(3, 1)

    a, b = M(), M()
    torch.save({"state_dict": {f"{n}.{k}": v for n in ("depth_net", "pose_net")
                               for k, v in getattr(a, n).state_dict().items()}}, tmp_path / "x.ckpt")
    runs.load_nets(b, runs.net_weights(tmp_path / "x.ckpt"))
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    torch.save({"depth_net": a.depth_net.state_dict()}, tmp_path / "w.pt")
    with pytest.raises(KeyError, match="pose_net"):
        runs.net_weights(tmp_path / "w.pt")
    assert set(runs.net_weights(tmp_path / "w.pt", nets=("depth_net",))) == {"depth_net"}
