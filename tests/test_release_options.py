"""The release's forms as options (issue 38, item 2): each option changes what it names, its default
keeps ours, and a bad value is an error that names the field (docs/fidelity.md, section 5)."""
import pytest
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import instantiate_class

from dcpi import geometry as geo
from dcpi.losses import LossConfig, bsca_loss, normal_loss
from dcpi.losses.normal import resize_pseudo_depth
from dcpi.models import DISFlowNet
from dcpi.models.flow import RAFTFlowNet
from dcpi.module import DCPIDepth
from tests.analytic import make_scene
from tests.test_losses import gt_inputs, run
from tests.test_module import TinyDepthNet, TinyPoseNet, batch_from_scene


# ------------------------------------------------------------------ LossConfig: defaults and validation
def test_release_options_keep_our_defaults():
    cfg = LossConfig()
    assert (cfg.normal_reduction, cfg.pseudo_depth_resize, cfg.bsca_error, cfg.bsca_scale,
            cfg.release_flow_bias) == ("sum", "nearest", "per_pixel", 0, False)
    assert not LossConfig(bsca=False).trains_flow_net() and LossConfig().trains_flow_net()


@pytest.mark.parametrize("field,value", [("normal_reduction", "median"), ("pseudo_depth_resize", "bicubic"),
                                         ("bsca_error", "per_channel"), ("bsca_scale", -1), ("bsca_scale", 1.5),
                                         ("bsca_scale", True), ("release_flow_bias", "yes")])
def test_a_bad_release_option_names_its_field(field, value):
    with pytest.raises(ValueError, match=f"LossConfig.{field}"):
        LossConfig(**{field: value})


def test_the_cli_parses_the_release_options_from_their_type_hints():
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--loss", type=LossConfig, default=LossConfig())
    cfg = parser.instantiate(parser.parse_args([
        "--loss.normal_reduction=mean", "--loss.pseudo_depth_resize=bilinear", "--loss.bsca_error=per_component",
        "--loss.bsca_scale=2", "--loss.release_flow_bias=true"]))
    loss = cfg.loss
    assert (loss.normal_reduction, loss.pseudo_depth_resize, loss.bsca_error, loss.bsca_scale,
            loss.release_flow_bias) == ("mean", "bilinear", "per_component", 2, True)
    with pytest.raises(Exception, match="bsca_error"):
        parser.parse_args(["--loss.bsca_error=per_channel"])


# ------------------------------------------------------------------ normal loss: reduction and resize
def _normal_inputs(B=2, H=24, W=32):
    g = torch.Generator().manual_seed(0)
    depth = 5 + torch.rand(B, 1, H, W, generator=g)
    pseudo = 3 + torch.rand(B, 1, H, W, generator=g)
    K = torch.tensor([[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]]).expand(B, 3, 3)
    return depth, pseudo, K


def test_normal_reduction_mean_is_the_release_mean_over_the_three_channels():
    depth, pseudo, K = _normal_inputs()
    s, mask = normal_loss(depth, pseudo, K)  # default: ours, the sum over the channels
    m, mask_m = normal_loss(depth, pseudo, K, reduction="mean")
    assert s > 0 and torch.equal(mask, mask_m)
    torch.testing.assert_close(m, s / 3)
    # the release's formula on the pixels that both keep: (n - n^).abs().mean()
    from kornia.geometry.depth import depth_to_normals
    diff = (depth_to_normals(depth, K) - depth_to_normals(pseudo, K)).abs()
    torch.testing.assert_close(m, diff.mean(1, keepdim=True)[mask].mean())
    with pytest.raises(ValueError, match="reduction"):
        normal_loss(depth, pseudo, K, reduction="max")


def test_the_objective_applies_normal_reduction():
    scene = make_scene(B=1, H=32, W=48)
    disps, flow = gt_inputs(scene)
    pseudo = scene["depth"] * (1 + 0.1 * torch.rand_like(scene["depth"]))
    out = {r: run(scene, LossConfig(normal_weight=0.01, normal_reduction=r), {0: disps[0] * 1.1}, flow,
                  cpg_on=False, pseudo_depth=pseudo) for r in ("sum", "mean")}
    assert out["sum"]["terms"]["normal"] > 0
    torch.testing.assert_close(out["mean"]["terms"]["normal"], out["sum"]["terms"]["normal"] / 3)
    torch.testing.assert_close(out["sum"]["loss"] - out["mean"]["loss"], 0.01 * out["sum"]["terms"]["normal"] * 2 / 3)


def test_pseudo_depth_of_another_size_is_resized_nearest_or_bilinear():
    g = torch.Generator().manual_seed(1)
    small = 2 + torch.rand(1, 1, 6, 8, generator=g)
    near = resize_pseudo_depth(small, (12, 16), "nearest")
    bil = resize_pseudo_depth(small, (12, 16), "bilinear")
    torch.testing.assert_close(near, F.interpolate(small, (12, 16), mode="nearest-exact"))
    torch.testing.assert_close(bil, F.interpolate(small, (12, 16), mode="bilinear", align_corners=False))
    assert not torch.equal(near, bil)
    assert resize_pseudo_depth(small, (6, 8), "bilinear") is small  # the same size: unchanged
    holed = small.clone()
    holed[..., 2, 3] = 0.0  # an invalid pixel is not blended into its neighbours
    out = resize_pseudo_depth(holed, (12, 16), "bilinear")
    assert (out[..., 3:7, 5:9] == 0).any() and (out[..., 4:6, 6:8] == 0).all() and (out[..., :2, :] > 0).all()
    # in the loss: the same prediction against the two resizes of one pseudo depth
    depth, _, K = _normal_inputs(B=1, H=12, W=16)
    pseudo_small = 3 + torch.rand(1, 1, 6, 8, generator=g)
    ln, _ = normal_loss(depth, pseudo_small, K, resize="nearest")
    lb, _ = normal_loss(depth, pseudo_small, K, resize="bilinear")
    torch.testing.assert_close(ln, normal_loss(depth, F.interpolate(pseudo_small, (12, 16), mode="nearest-exact"), K)[0])
    assert ln != lb


def test_the_objective_resizes_a_pseudo_depth_of_another_size_by_pseudo_depth_resize():
    scene = make_scene(B=1, H=32, W=48)
    disps, flow = gt_inputs(scene)
    pseudo = F.interpolate(scene["depth"], (16, 24), mode="area") * (1 + 0.1 * torch.rand(1, 1, 16, 24))
    out = {r: run(scene, LossConfig(normal_weight=0.01, pseudo_depth_resize=r), {0: disps[0] * 1.1}, flow,
                  cpg_on=False, pseudo_depth=pseudo)["terms"]["normal"] for r in ("nearest", "bilinear")}
    depth = run(scene, LossConfig(), {0: disps[0] * 1.1}, flow, cpg_on=False)["maps"]["depth"]
    for r, value in out.items():
        torch.testing.assert_close(value, normal_loss(depth, resize_pseudo_depth(pseudo, (32, 48), r), scene["K"])[0])
    assert out["nearest"] != out["bilinear"]


# ------------------------------------------------------------------ L_b (eq. 16): error form and scale
def test_bsca_per_component_is_the_release_formula():
    # pixel 0: u off by 0.5, v off by 2 -> per pixel (0.5 + 2) / 4 = 0.625 >= 0.5 is an outlier;
    # per component, u's 0.25 is kept and v's ~1.0 is not. pixel 1: both components kept.
    fo = torch.tensor([[[[2.0, 1.0]], [[2.0, -1.0]]]])
    fr = torch.tensor([[[[2.5, 1.1]], [[4.0, -1.2]]]])
    valid = torch.ones(1, 1, 1, 2, dtype=torch.bool)
    pp = bsca_loss(fr, fo, valid, 0.5)
    pc = bsca_loss(fr, fo, valid, 0.5, error="per_component")
    assert pp.mask.tolist() == [[[[False, True]]]] and pp.loss.item() == pytest.approx(0.3 / 2)
    rel = ((fo - fr) / (fo + 1e-5)).abs()  # the release's abs((flow - rig) / (flow + 1e-5))
    keep = rel < 0.5
    assert keep.tolist() == [[[[True, True]], [[False, True]]]]
    assert pc.loss.item() == pytest.approx(rel[keep].mean().item(), rel=1e-6)
    assert pc.mask.tolist() == [[[[True, True]]]] and pc.error.shape == (1, 1, 1, 2)
    with pytest.raises(ValueError, match="error"):
        bsca_loss(fr, fo, valid, 0.5, error="per_channel")


def test_the_objective_applies_bsca_error():
    scene = make_scene(B=1, H=32, W=48)
    disps, flow = gt_inputs(scene)
    fo = flow + torch.tensor([0.3, -0.2]).view(1, 2, 1, 1)
    outs = {e: run(scene, LossConfig(cgdc=False, dpc=False, bsca_error=e), disps, fo) for e in ("per_pixel",
                                                                                                  "per_component")}
    b = outs["per_component"]
    want = bsca_loss(b["maps"]["flow_rigid"], fo, torch.ones_like(b["masks"]["bsca"]), 0.5, "per_component")
    # flow_rigid's own validity (in front of the camera) holds everywhere on this scene
    torch.testing.assert_close(b["terms"]["bsca"], want.loss)
    assert abs(b["terms"]["bsca"] - outs["per_pixel"]["terms"]["bsca"]) > 1e-3


def test_bsca_scale_takes_the_rigid_flow_from_that_scale():
    scene = make_scene(B=1, H=32, W=48)
    disps, flow = gt_inputs(scene, scales=3)
    disps[2] = disps[2] * 1.3  # only scale 2 is off
    outs = {s: run(scene, LossConfig(cgdc=False, dpc=False, bsca_scale=s), disps, flow) for s in (0, 2)}
    assert outs[0]["terms"]["bsca"] < 0.05 < outs[2]["terms"]["bsca"]  # scale 0 is the exact depth
    up = F.interpolate(disps[2], (32, 48), mode="bilinear", align_corners=False)
    depth2 = geo.disp_to_depth(up, 0.1, 100.0)[1]
    torch.testing.assert_close(outs[2]["maps"]["flow_rigid"], geo.rigid_flow(depth2, scene["K"], scene["poses"][1])[0])
    torch.testing.assert_close(outs[2]["maps"]["depth"], outs[0]["maps"]["depth"])  # L_c, L_d, eval: scale 0
    with pytest.raises(ValueError, match="LossConfig.bsca_scale"):
        run(scene, LossConfig(bsca_scale=3), disps, flow)


# ------------------------------------------------------------------ the release's pixel -> flow bias
def test_release_flow_bias_is_the_releases_conversion():
    B, H, W = 2, 5, 7
    flow = torch.randn(B, 2, H, W, dtype=torch.float64)
    grid = geo.pixel_grid(B, H, W, dtype=torch.float64)
    proj = grid + flow
    # the release: Project3D normalises by (W-1, H-1) to [-1, 1]; the flow multiplies back by W/2, H/2
    size1 = torch.tensor([W - 1.0, H - 1.0], dtype=torch.float64).view(1, 2, 1, 1)
    size = torch.tensor([W, H], dtype=torch.float64).view(1, 2, 1, 1)
    release = ((proj / size1 - 0.5) * 2 + 1) * size / 2 - grid
    torch.testing.assert_close(geo.release_flow_bias(flow), release)
    zero = geo.release_flow_bias(torch.zeros(1, 2, H, W))
    assert zero[0, 0, :, -1].eq(1).all() and zero[0, 1, -1].eq(1).all() and zero[0, :, 0, 0].eq(0).all()
    with pytest.raises(ValueError, match="H, W >= 2"):
        geo.release_flow_bias(torch.zeros(1, 2, 1, 4))


def test_release_flow_bias_is_off_by_default_and_biases_lb_and_subtracted_frot():
    scene = make_scene(B=1, H=32, W=48)
    disps, flow = gt_inputs(scene)
    off = run(scene, LossConfig(cgdc=False, dpc=False), disps, flow)
    on = run(scene, LossConfig(cgdc=False, dpc=False, release_flow_bias=True), disps, flow)
    torch.testing.assert_close(off["maps"]["flow_rigid"], flow)
    torch.testing.assert_close(on["maps"]["flow_rigid"], geo.release_flow_bias(flow))
    assert off["terms"]["bsca"] < 1e-4 < on["terms"]["bsca"]  # exact flow: only the bias is left
    kw = dict(cgdc=False, bsca=False, dpc_outlier=None, derotation="subtract")
    d_off = run(scene, LossConfig(**kw), disps, flow)["terms"]["dpc"]
    d_on = run(scene, LossConfig(**kw, release_flow_bias=True), disps, flow)["terms"]["dpc"]
    assert d_on != d_off
    hom = {b: run(scene, LossConfig(cgdc=False, bsca=False, dpc_outlier=None, release_flow_bias=b), disps, flow)
           for b in (False, True)}
    torch.testing.assert_close(hom[True]["terms"]["dpc"], hom[False]["terms"]["dpc"])  # no F^Rot to bias


# ------------------------------------------------------------------ who trains the flow net
@pytest.mark.parametrize("term", ["cgdc", "dpc"])
def test_flow_in_the_routing_lets_lc_and_ld_reach_the_flow(term):
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    others = {"cgdc": False, "dpc": False, "bsca": False, f"{term}_outlier": None}
    others.pop(term)
    for grad, flow_moves in ((None, False), (["depth", "pose_tz", "flow"], True)):
        fo = (flow + 0.2).requires_grad_()
        cfg = LossConfig(**others) if grad is None else LossConfig(**others, **{f"{term}_grad": grad})
        out = run(scene, cfg, {0: (disps[0] * 1.05).requires_grad_()}, fo)
        out["terms"][term].backward()
        assert (fo.grad is not None and bool(fo.grad.abs().sum() > 0)) == flow_moves, (term, grad)


def _tiny_module(flow_net, **loss):
    return DCPIDepth(TinyDepthNet(), TinyPoseNet(), flow_net, loss=LossConfig(**loss), log_images_every_n_steps=0)


def test_cgdc_flow_routing_trains_the_flow_net_with_bsca_off():
    scene = make_scene(B=1, H=64, W=96)
    batch = batch_from_scene(scene)
    exact, _ = geo.rigid_flow(scene["depth"], scene["K"], scene["poses"][1])
    frozen = _tiny_module(DISFlowNet(refine=True), bsca=False, dpc=False)
    assert not any(p.requires_grad for p in frozen.flow_net.parameters())
    assert [g["name"] for g in frozen.configure_optimizers()["optimizer"].param_groups] == ["depth", "pose"]
    m = _tiny_module(DISFlowNet(refine=True), bsca=False, dpc=False, cgdc_outlier=None,
                     cgdc_grad=["depth", "pose_tz", "flow"])
    assert all(p.requires_grad for p in m.flow_net.parameters())
    assert [g["name"] for g in m.configure_optimizers()["optimizer"].param_groups] == ["depth", "pose", "flow"]
    m.flow_net.prior = lambda img_t, img_s: exact.to(img_t) + 0.3
    m.train()
    out = m.compute_losses(batch, cpg_on=True, dpc_on=False)
    out["terms"]["cgdc"].backward()
    assert m.flow_net.refiner.head.weight.grad.abs().sum() > 0


# ------------------------------------------------------------------ RAFT's BatchNorm during BSCA
def _batchnorms(net):
    return [x for x in net.modules() if isinstance(x, torch.nn.modules.batchnorm._BatchNorm)]


def test_raft_freeze_bn_false_from_config_keeps_batchnorm_training_during_bsca():
    spec = {"class_path": "dcpi.models.flow.RAFTFlowNet",
            "init_args": {"weights": None, "num_flow_updates": 1, "freeze_bn": False}}
    raft = instantiate_class((), spec)
    assert isinstance(raft, RAFTFlowNet) and raft.freeze_bn is False
    m = _tiny_module(raft, cgdc=False, dpc=False, bsca_outlier=None)  # BSCA only, the release's routing (bsca_grad: [flow])
    assert m.hparams["flow_net"]["init_args"]["freeze_bn"] is False  # recorded: a checkpoint rebuilds it
    m.train()
    bns = _batchnorms(m.flow_net)
    assert bns and all(x.training for x in bns)
    scene = make_scene(B=2, H=128, W=128)
    before = [x.running_mean.clone() for x in bns]
    out = m.compute_losses(batch_from_scene(scene), cpg_on=True, dpc_on=False)
    assert out["terms"]["bsca"] > 0
    assert any(not torch.equal(b, x.running_mean) for b, x in zip(before, bns, strict=True))  # the stats moved
    # the default (RAFT's fine-tuning recipe, ours): frozen BatchNorm while the rest trains
    m = _tiny_module(RAFTFlowNet(weights=None, num_flow_updates=1), cgdc=False, dpc=False)
    m.train()
    assert m.flow_net.training and not any(x.training for x in _batchnorms(m.flow_net))
