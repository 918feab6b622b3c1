"""DCPIDepth LightningModule: wiring, switches, optimisation, every backbone and flow net, and the
checkpoint of a model built in Python (it records its networks)."""
import importlib
import json

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from dcpi.geometry import rigid_flow
from dcpi.losses import CPGSchedule, LossConfig
from dcpi.models import DepthNet, DISFlowNet, PoseNet, create_depth_net, create_flow_net, list_depth_nets
from dcpi.module import DCPIDepth
from dcpi.optim import OptimConfig
from tests.analytic import make_scene


class TinyDepthNet(DepthNet):
    """Two convolutions: a DepthNet of a few hundred parameters (its sigmoid disparity at 4 scales)."""

    def __init__(self, width: int = 4, bias: float = 0.0) -> None:
        super().__init__()
        self.encoder = nn.Conv2d(3, width, 3, padding=1)
        self.decoder = nn.Conv2d(width, 1, 3, padding=1)
        nn.init.constant_(self.decoder.bias, bias)

    def _forward(self, x):
        d = torch.sigmoid(self.decoder(torch.relu(self.encoder(x))))
        return {s: F.avg_pool2d(d, 2**s) if s else d for s in range(self.num_scales)}


class TinyPoseNet(PoseNet):
    """A PoseNet of one strided convolution and a linear layer instead of the ResNet-18."""

    def __init__(self, width: int = 4) -> None:
        nn.Module.__init__(self)  # not PoseNet's ResNet-18
        self.encoder = nn.Conv2d(6, width, 3, stride=4, padding=1)
        self.decoder = nn.Linear(width, 6)

    def forward(self, img_a, img_b):
        return 0.01 * self.decoder(self.encoder(torch.cat([img_a, img_b], 1)).mean(dim=(2, 3)))


def batch_from_scene(scene):
    B = scene["frames"].shape[0]
    return {
        "frames": scene["frames"],
        "frames_aug": scene["frames"].clone(),
        "K": scene["K"],
        "frame_ids": torch.tensor([scene["frame_ids"]] * B),
    }


def make_module(depth="resnet18", flow="opencv_dis", **kw):
    flow_kwargs = {"refine": True} if flow == "opencv_dis" else {"weights": None, "num_flow_updates": 2}
    return DCPIDepth(
        depth_net=create_depth_net(depth),
        pose_net=PoseNet(),
        flow_net=create_flow_net(flow, **flow_kwargs),
        log_images_every_n_steps=0,
        **kw,
    )


def test_bsca_switch_freezes_the_flow_net():
    m = make_module(loss=LossConfig(bsca=False))
    assert all(not p.requires_grad for p in m.flow_net.parameters())
    m.train()
    assert not m.flow_net.training
    groups = m.configure_optimizers()["optimizer"].param_groups
    assert [g["name"] for g in groups] == ["depth", "pose"]
    m = make_module(loss=LossConfig(bsca=True))
    assert all(p.requires_grad for p in m.flow_net.parameters())
    groups = m.configure_optimizers()["optimizer"].param_groups
    assert [g["name"] for g in groups] == ["depth", "pose", "flow"]
    assert groups[0]["lr"] == pytest.approx(1e-4) and groups[0]["weight_decay"] == pytest.approx(1e-2)


def test_cpg_losses_need_a_flow_net():
    with pytest.raises(ValueError, match="flow_net"):
        DCPIDepth(create_depth_net("resnet18"), PoseNet(), None)
    DCPIDepth(create_depth_net("resnet18"), PoseNet(), None, loss=LossConfig(cgdc=False, dpc=False, bsca=False))


def _optimise(term: str | None, steps: int = 8, **loss) -> tuple[dict, dict]:
    """Terms (and ``loss``) before and after ``steps`` Adam steps on one term, or the whole
    objective for None, from the same seeded module and batch (``loss``: LossConfig fields)."""
    torch.manual_seed(0)
    scene = make_scene(B=2, H=64, W=96, t=(0.05, 0.0, -0.5), rot=(0.0, 0.0, 0.0))
    batch = batch_from_scene(scene)
    # a freshly initialised DepthNet predicts a nearly flat depth, so |C^D| ~ 0 and every pixel
    # is a DPC outlier (>= 0.2); the mask is widened here so that L_d is measurable at step 0
    m = make_module(loss=LossConfig(dpc_outlier=None, **loss))
    # the prior is the scene's exact flow to frame +1, not OpenCV's DIS: DIS's output changes between
    # OpenCV releases (4.14 and 5.1 give these 8 steps different outcomes), which would make the test
    # a test of the installed OpenCV. The refiner on top of it is trained as usual.
    exact, _ = rigid_flow(scene["depth"], scene["K"], scene["poses"][1])
    m.flow_net.prior = lambda img_t, img_s: exact.to(img_t)
    m.train()
    opt = torch.optim.Adam([p for p in m.parameters() if p.requires_grad], lr=3e-4)

    def values(out):
        return {"loss": out["loss"].item(), **{k: v.item() for k, v in out["terms"].items()}}

    first = None
    for _ in range(steps):
        out = m.compute_losses(batch, cpg_on=True, dpc_on=True)
        first = first or values(out)
        opt.zero_grad()
        (out["loss"] if term is None else out["terms"][term]).backward()
        opt.step()
    return first, values(m.compute_losses(batch, True, True))


@pytest.mark.parametrize("term", ["photometric", "cgdc", "dpc", "bsca"])
def test_optimisation_steps_reduce_each_enabled_loss(term):
    """Each term's gradient descends it: 8 Adam steps on that term alone cut it by at least 10 %.
    (Jointly, on a fresh network, the raw L_d of a flat depth is ~570 and its 0.002 weight still
    dominates: the photometric term may then rise for a few steps, and which way it moves depends on
    the CPU's rounding. The joint objective must fall; see the next test.) L_b is descended
    through depth and pose here (the paper's routing): with the default (the release's), it
    updates only the FlowNet, whose few refiner weights move it too little in 8 steps."""
    first, last = _optimise(term, **({"bsca_grad": ["depth", "pose", "flow"]} if term == "bsca" else {}))
    assert first[term] > 0, term
    assert last[term] < 0.9 * first[term], (term, first[term], last[term])


def test_optimisation_steps_reduce_the_joint_objective():
    first, last = _optimise(None)
    assert last["loss"] < 0.9 * first["loss"], (first["loss"], last["loss"])
    assert last["cgdc"] < first["cgdc"] and last["dpc"] < first["dpc"]
    # not L_b: under the default (release) routing it trains only the FlowNet's refiner, while the
    # other terms move the depth and pose that its rigid flow is made of, so jointly it may rise
    # (0.361 -> 0.377 here); the per-term test shows that its own gradient descends it.


@pytest.mark.parametrize("depth", list_depth_nets())
def test_training_step_every_backbone(depth):
    scene = make_scene(B=1, H=64, W=128)
    m = make_module(depth=depth)
    m.train()
    out = m.compute_losses(batch_from_scene(scene), cpg_on=True, dpc_on=True)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    grads = [p.grad for p in m.depth_net.parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("flow", ["opencv_dis", "raft_small", "raft_large"])
def test_training_step_every_flow_net(flow):
    scene = make_scene(B=1, H=128, W=128)
    # randomly initialised RAFT returns arbitrary flow: every pixel would be an L_b outlier
    m = make_module(flow=flow, loss=LossConfig(bsca_outlier=None))
    m.train()
    out = m.compute_losses(batch_from_scene(scene), cpg_on=True, dpc_on=True)
    assert torch.isfinite(out["loss"]) and out["terms"]["bsca"] > 0
    out["loss"].backward()
    fgrads = [p.grad for p in m.flow_net.parameters() if p.requires_grad]
    assert fgrads and any(g is not None and g.abs().sum() > 0 for g in fgrads)


def test_warmup_skips_the_flow_net(monkeypatch):
    m = make_module()
    calls = []
    monkeypatch.setattr(DISFlowNet, "forward", lambda self, a, b: calls.append(1) or torch.zeros(a.shape[0], 2, *a.shape[-2:]))
    out = m.compute_losses(batch_from_scene(make_scene(B=1)), cpg_on=False, dpc_on=False)
    assert not calls and out["terms"]["cgdc"].item() == 0.0


def test_pose_group_anneals_to_its_own_floor():
    """``pose_lr_min`` (the release: 1e-5) floors only the pose group; the others keep lr_min."""
    m = make_module(optim=OptimConfig(pose_lr_min=1e-5, lr_cycle_epochs=4))
    conf = m.configure_optimizers()
    opt, sched = conf["optimizer"], conf["lr_scheduler"]["scheduler"]
    for _ in range(3):  # the last epoch of the first cycle: every group sits just above its floor
        opt.step()
        sched.step()
    lrs = {g["name"]: g["lr"] for g in opt.param_groups}
    assert set(lrs) == {"depth", "pose", "flow"}
    floor = {"depth": 5e-6, "pose": 1e-5, "flow": 5e-6}
    for name, lr in lrs.items():
        assert floor[name] < lr < floor[name] + 0.2 * (1e-4 - floor[name]), (name, lr)
    opt.step()
    sched.step()  # a warm restart at epoch 4: back to 0.9 x lr
    assert {g["name"]: g["lr"] for g in opt.param_groups}["pose"] == pytest.approx(0.9e-4)


def test_settings_are_typed_dataclasses_stored_as_plain_dicts():
    """LossConfig / OptimConfig / CPGSchedule are init arguments; the hyper-parameters hold them
    as dicts (a checkpoint loads with weights_only=True) and leave the networks out."""
    m = make_module(loss=LossConfig(cpg_weight=0.05), optim=OptimConfig(lr=3e-4),
                    schedule=CPGSchedule(cpg_warmup_epochs=0))
    assert m.loss_cfg.cpg_weight == 0.05 and m.optim_cfg.lr == 3e-4 and m.cpg_schedule.cpg_warmup_epochs == 0
    hp = dict(m.hparams)
    assert hp["loss"]["cpg_weight"] == 0.05 and hp["optim"]["lr"] == 3e-4 and hp["schedule"]["dpc_start_epoch"] is None
    # the networks as their configs, not as modules
    assert hp["depth_net"] == {"class_path": "dcpi.models.resnet.ResNet18DepthNet", "init_args": {
        "pretrained": False, "weights_path": None, "strict_load": None, "upsample_mode": "bilinear",
        "trust_pickled_weights": False}}
    assert hp["flow_net"]["class_path"] == "dcpi.models.flow.DISFlowNet" and hp["flow_net"]["init_args"]["refine"] is True
    assert all(isinstance(v, (dict, list, int, float, str, type(None))) for v in hp.values())
    # dicts are accepted too (what a checkpoint's hyper-parameters hold)
    m2 = make_module(loss=hp["loss"], optim=hp["optim"], schedule=hp["schedule"])
    assert m2.loss_cfg == m.loss_cfg and m2.optim_cfg == m.optim_cfg and m2.cpg_schedule == m.cpg_schedule
    # the default instances are not shared between modules
    a, b = make_module(), make_module()
    a.loss_cfg.cgdc_grad.append("flow")
    assert b.loss_cfg.cgdc_grad == ["depth", "pose_tz"] and LossConfig().cgdc_grad == ["depth", "pose_tz"]


def test_compile_option_compiles_the_networks_for_fit_only(monkeypatch):
    """``compile: true`` compiles the DepthNet and PoseNet (in place) when ``fit`` sets the module
    up, and leaves test/predict/validate eager; nothing else is switched (no teardown to undo)."""
    import dcpi.models.compile as comp

    calls = []
    monkeypatch.setattr(comp, "compile_networks", lambda m: calls.append(m))
    model = DCPIDepth(TinyDepthNet(), TinyPoseNet(), compile=True, loss=LossConfig(cgdc=False, dpc=False, bsca=False))
    assert model.hparams.compile is True
    for stage in ("test", "predict", "validate"):
        model.setup(stage)
        model.teardown(stage)
    assert calls == []
    model.setup("fit")
    model.teardown("fit")
    assert calls == [model]
    eager = DCPIDepth(TinyDepthNet(), TinyPoseNet(), loss=LossConfig(cgdc=False, dpc=False, bsca=False))
    eager.setup("fit")
    assert calls == [model]


# ---------------------------------------------------------------------- a module that records itself
def tiny_model() -> DCPIDepth:
    torch.manual_seed(0)
    return DCPIDepth(depth_net=TinyDepthNet(width=6, bias=-1.0), pose_net=TinyPoseNet(width=5),
                     flow_net=DISFlowNet(refine=True), log_images_every_n_steps=0, diagnostics_samples=0,
                     loss=LossConfig(cpg_weight=0.05), optim=OptimConfig(lr=3e-4),
                     schedule=CPGSchedule(cpg_warmup_epochs=0))


@pytest.fixture(scope="module")
def python_checkpoint(tiny_synthetic, module_tmp):
    """A DCPIDepth built in Python (no CLI), trained 2 steps on the tiny set by a plain Trainer and
    saved: (the model, its DataModule, the checkpoint's path)."""
    import lightning as L

    from dcpi.data import SyntheticDataModule

    out = module_tmp("python_built")
    model = tiny_model()
    dm = SyntheticDataModule(data_root=str(tiny_synthetic), batch_size=2, num_workers=0)
    trainer = L.Trainer(max_steps=2, limit_val_batches=0, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(out),
                        accelerator="cpu", devices=1)
    trainer.fit(model, datamodule=dm)
    path = out / "python_built.ckpt"
    trainer.save_checkpoint(path)
    return model, dm, path


def test_a_model_built_in_python_records_its_networks(python_checkpoint):
    model, _, path = python_checkpoint
    hp = torch.load(path, map_location="cpu", weights_only=True)["hyper_parameters"]
    here = TinyDepthNet.__module__
    assert hp["depth_net"] == {"class_path": f"{here}.TinyDepthNet", "init_args": {"width": 6, "bias": -1.0}}
    assert hp["pose_net"] == {"class_path": f"{here}.TinyPoseNet", "init_args": {"width": 5}}
    assert hp["flow_net"] == {"class_path": "dcpi.models.flow.DISFlowNet", "init_args": {
        "preset": "medium", "refine": True, "weights_path": None, "strict_load": None, "trust_pickled_weights": False}}
    assert hp["loss"]["cpg_weight"] == 0.05 and hp["schedule"]["cpg_warmup_epochs"] == 0


def test_a_model_built_in_python_reloads_with_load_from_checkpoint(python_checkpoint):
    model, dm, path = python_checkpoint
    loaded = DCPIDepth.load_from_checkpoint(path, map_location="cpu")
    assert (type(loaded.depth_net), type(loaded.pose_net), type(loaded.flow_net)) == (TinyDepthNet, TinyPoseNet, DISFlowNet)
    assert (loaded.loss_cfg, loaded.optim_cfg, loaded.cpg_schedule) == (model.loss_cfg, model.optim_cfg, model.cpg_schedule)
    assert loaded.flow_net.trainable  # BSCA on: the refiner is trained, as in the saved model
    trained = model.state_dict()
    assert loaded.state_dict().keys() == trained.keys()
    assert not all(torch.equal(v, tiny_model().state_dict()[k]) for k, v in trained.items())  # 2 steps moved it
    model.eval()
    loaded.eval()
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader()))
    with torch.no_grad():
        image = batch["frames"][:, model.frame_ids.index(0)]
        assert torch.equal(loaded(image), model(image))
        a, b = (m.compute_losses(batch, cpg_on=True, dpc_on=True) for m in (model, loaded))
    assert a["terms"].keys() == b["terms"].keys()
    for k in a["terms"]:
        assert torch.equal(a["terms"][k], b["terms"][k]), k
    assert a["terms"]["cgdc"] > 0  # the flow net's output (through D^G, eq. 7) is in the comparison


def test_a_model_built_in_python_is_tested_by_the_cli(python_checkpoint, tiny_synthetic, tmp_path, capsys):
    """``dcpi test --ckpt_path`` on the Python-built checkpoint rebuilds the tiny networks from its
    hyper-parameters (the config's ResNet18 is replaced) and scores what the model itself scores."""
    import lightning as L

    import dcpi.cli as cli
    from tests.conftest import SYNTHETIC_CONFIG, synthetic_data_args

    model, dm, path = python_checkpoint
    own = L.Trainer(logger=False, enable_progress_bar=False, default_root_dir=str(tmp_path / "own"), accelerator="cpu",
                    devices=1)
    own.test(model, datamodule=dm, verbose=False)
    expected = next(cb for cb in own.callbacks if hasattr(cb, "results") and cb.results).results
    logs = tmp_path / "cli"
    assert cli.main(["test", "--config", SYNTHETIC_CONFIG, *synthetic_data_args(tiny_synthetic),
                     "--trainer.default_root_dir", str(logs), "--trainer.logger.init_args.save_dir", str(logs),
                     "--ckpt_path", str(path)]) == 0
    assert "Abs Rel" in capsys.readouterr().out
    got = json.loads(next(logs.rglob("metrics.json")).read_text())
    assert got["regions"].keys() == expected["regions"].keys()
    for region, metrics in expected["regions"].items():
        for k, v in metrics.items():
            if isinstance(v, float):
                assert got["regions"][region][k] == pytest.approx(v, rel=1e-6, abs=1e-9), (region, k)


def _resolve(class_path: str) -> type:
    module, _, name = class_path.rpartition(".")
    return getattr(importlib.import_module(module), name)


def test_the_recorded_configs_are_those_the_cli_builds_from(tiny_synthetic):
    """What a network records is what the CLI's config says of it (the same class and every init
    argument), so the module's own record serves the CLI's runs as well."""
    import dcpi.cli as cli
    from dcpi.models.record import network_config
    from dcpi.module import NETWORKS
    from tests.conftest import SYNTHETIC_CONFIG, synthetic_data_args

    built = cli.DCPICLI(args=["--config", SYNTHETIC_CONFIG, *synthetic_data_args(tiny_synthetic)], run=False)
    try:
        dumped = built.config_dump["model"]["init_args"]
        for name in NETWORKS:
            recorded = network_config(getattr(built.model, name))
            assert _resolve(recorded["class_path"]) is _resolve(dumped[name]["class_path"]), name
            assert recorded["init_args"] == dumped[name]["init_args"], name
    finally:
        built.close()
