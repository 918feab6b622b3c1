"""DCPIDepth LightningModule: wiring, switches, optimisation, every backbone and flow net."""
import pytest
import torch

from dcpi.geometry import rigid_flow
from dcpi.losses import LossConfig
from dcpi.models import DISFlowNet, PoseNet, create_depth_net, create_flow_net, list_depth_nets
from dcpi.module import DCPIDepth
from dcpi.optim import CPGSchedule, OptimConfig
from tests.analytic import make_scene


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
    assert not {"depth_net", "pose_net", "flow_net"} & set(hp)
    assert all(isinstance(v, (dict, list, int, float, str, type(None))) for v in hp.values())
    # dicts are accepted too (what a checkpoint's hyper-parameters hold)
    m2 = make_module(loss=hp["loss"], optim=hp["optim"], schedule=hp["schedule"])
    assert m2.loss_cfg == m.loss_cfg and m2.optim_cfg == m.optim_cfg and m2.cpg_schedule == m.cpg_schedule
    # the default instances are not shared between modules
    a, b = make_module(), make_module()
    a.loss_cfg.cgdc_grad.append("flow")
    assert b.loss_cfg.cgdc_grad == ["depth", "pose_tz"] and LossConfig().cgdc_grad == ["depth", "pose_tz"]


def test_flat_arguments_of_earlier_versions_go_to_their_dataclass():
    """Old scripts and checkpoints (flat ``cgdc=False, lr=..., cpg_warmup_epochs=...``) still work."""
    m = make_module(cgdc=False, lr=3e-4, cpg_warmup_epochs=0, pose_lr_min=1e-5)
    assert m.loss_cfg == LossConfig(cgdc=False)
    assert m.optim_cfg == OptimConfig(lr=3e-4, pose_lr_min=1e-5)
    assert m.cpg_schedule == CPGSchedule(cpg_warmup_epochs=0)
    assert "cgdc" not in m.hparams and m.hparams["loss"]["cgdc"] is False
    with pytest.raises(TypeError, match="no_such_setting"):
        make_module(no_such_setting=1)


def test_compile_option_compiles_for_fit_only(monkeypatch):
    """``compile: true`` compiles the DepthNet and PoseNet and the loss kernel when ``fit`` sets the
    module up, restores the eager kernel at its teardown, and leaves test/predict eager."""
    import dcpi.models.compile as comp

    calls = []
    monkeypatch.setattr(comp, "compile_networks", lambda m: calls.append(("nets", m)))
    monkeypatch.setattr(comp, "compile_losses", lambda on: calls.append(("losses", on)))
    model = DCPIDepth(create_depth_net("resnet18", pretrained=False), PoseNet(pretrained=False), compile=True,
                      loss=LossConfig(cgdc=False, dpc=False, bsca=False))
    assert model.hparams.compile is True
    for stage in ("test", "predict", "validate"):
        model.setup(stage)
        model.teardown(stage)
    assert calls == []
    model.setup("fit")
    assert calls == [("nets", model), ("losses", True)]
    model.teardown("fit")
    assert calls[-1] == ("losses", False)
    eager = DCPIDepth(create_depth_net("resnet18", pretrained=False), PoseNet(pretrained=False),
                      loss=LossConfig(cgdc=False, dpc=False, bsca=False))
    eager.setup("fit")
    assert len(calls) == 3
