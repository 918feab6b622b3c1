"""Loss tests against analytic ground truth (tests/analytic.py renders a textured plane)."""
import dataclasses

import pytest
import torch
from kornia.geometry.conversions import rotation_matrix_to_axis_angle

from dcpi import geometry as geo
from dcpi.losses import (
    LossConfig,
    bsca_loss,
    cgdc_loss,
    cpg_schedule,
    dcpi_objective,
    dpc_loss,
    dpc_start_epoch,
    masked_mean,
    min_reprojection_loss,
    photometric_error,
    ssim_dissimilarity,
)
from tests.analytic import make_scene


def depth_to_disp(depth, min_depth=0.1, max_depth=100.0):
    """Inverse of disp_to_depth, to feed GT depth where a DepthNet output is expected."""
    lo, hi = 1 / max_depth, 1 / min_depth
    return ((1 / depth) - lo) / (hi - lo)


def gt_inputs(scene, scales=1):
    disp = depth_to_disp(scene["depth"])
    disps = {s: torch.nn.functional.interpolate(disp, scale_factor=1 / 2**s, mode="bilinear") if s else disp
             for s in range(scales)}
    flow, _ = geo.rigid_flow(scene["depth"], scene["K"], scene["poses"][1])
    return disps, flow


def run(scene, cfg, disps, flow, **kw):
    return dcpi_objective(scene["frames"], scene["frame_ids"], disps, scene["poses"], scene["K"], cfg, flow=flow, **kw)


def test_masked_mean_empty_is_zero_and_finite():
    x = torch.randn(2, 1, 4, 4, requires_grad=True)
    m = torch.zeros(2, 1, 4, 4, dtype=torch.bool)
    out = masked_mean(x, m)
    assert out.item() == 0.0
    out.backward()
    assert torch.isfinite(x.grad).all() and (x.grad == 0).all()
    m[0, 0, 1, 1] = True
    assert masked_mean(x, m).item() == pytest.approx(x[0, 0, 1, 1].item())


def test_ssim_identity_and_range():
    x = torch.rand(2, 3, 16, 16)
    assert ssim_dissimilarity(x, x).abs().max() < 1e-5
    y = torch.rand(2, 3, 16, 16)
    d = ssim_dissimilarity(x, y)
    assert (d >= 0).all() and (d <= 1).all() and d.mean() > 0.1
    e = photometric_error(x, y)
    assert e.shape == (2, 1, 16, 16)
    torch.testing.assert_close(e, 0.85 * d.mean(1, keepdim=True) + 0.15 * (x - y).abs().mean(1, keepdim=True))


def test_min_reprojection_automask():
    rep = [torch.tensor([[[[0.1, 0.5]]]]), torch.tensor([[[[0.3, 0.4]]]])]
    idt = [torch.tensor([[[[0.2, 0.3]]]]), torch.tensor([[[[0.9, 0.9]]]])]
    loss, mn, mask = min_reprojection_loss(rep, idt, mean_over="valid")
    assert mask.tolist() == [[[[True, False]]]]
    assert loss.item() == pytest.approx(0.1)
    loss, _, mask = min_reprojection_loss(rep, None, mean_over="valid")
    assert mask.all() and loss.item() == pytest.approx(0.25)
    # Monodepth2's mean: every pixel counts, an auto-masked one with its identity error
    rep_g = [r.clone().requires_grad_() for r in rep]
    loss, _, mask = min_reprojection_loss(rep_g, idt)  # the default
    assert mask.tolist() == [[[[True, False]]]]
    assert loss.item() == pytest.approx((0.1 + (0.3 + 1e-5)) / 2)
    loss.backward()
    assert rep_g[0].grad.tolist() == [[[[0.5, 0.0]]]] and rep_g[1].grad.abs().sum() == 0
    with pytest.raises(ValueError, match="mean_over"):
        min_reprojection_loss(rep, idt, mean_over="median")


def test_mean_over_all_is_the_valid_mean_gradient_scaled_by_the_valid_fraction():
    """The auto-masked pixels add identity errors, which have no gradient: Monodepth2's mean over
    all pixels has the gradient of the mean over valid pixels times the valid fraction."""
    g = torch.Generator().manual_seed(3)
    rep = [torch.rand(2, 1, 8, 12, generator=g, requires_grad=True) for _ in range(2)]
    idt = [torch.rand(2, 1, 8, 12, generator=g) for _ in range(2)]
    loss_all, _, mask = min_reprojection_loss(rep, idt, mean_over="all")
    grads_all = torch.autograd.grad(loss_all, rep)
    loss_valid, _, mask_v = min_reprojection_loss(rep, idt, mean_over="valid")
    grads_valid = torch.autograd.grad(loss_valid, rep)
    frac = mask.float().mean()
    assert torch.equal(mask, mask_v) and 0.2 < frac < 0.8  # both kinds of pixel are present
    for ga, gv in zip(grads_all, grads_valid, strict=True):
        torch.testing.assert_close(ga, frac * gv)


def test_gt_substitution_photometric_floor_and_cpg_zero():
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    cfg = LossConfig(automask=False)
    out = run(scene, cfg, disps, flow)
    terms = out["terms"]
    # floor: bilinear resampling error of a smooth texture; a wrong depth is far above it
    assert terms["photometric"] < 0.01
    wrong = {0: depth_to_disp(scene["depth"] * 0.5)}
    assert run(scene, cfg, wrong, flow)["terms"]["photometric"] > 3 * terms["photometric"]
    assert terms["cgdc"] < 1e-4
    assert terms["bsca"] < 1e-4
    assert out["fractions"]["cgdc"] > 0.95 and out["fractions"]["bsca"] > 0.95



def test_dpc_near_zero_on_gt_and_derotation():
    """With R = I eq. (9) is exact and L_d is at its discretisation floor. With R != I the
    printed subtraction F^O - F^Rot is only a first-order de-rotation; the exact homography
    de-rotation (``derotation="homography"``) restores the floor."""
    cfg = LossConfig(automask=False)
    s = make_scene(rot=(0.0, 0.0, 0.0))
    d, f = gt_inputs(s)
    out = run(s, cfg, d, f)
    assert out["terms"]["dpc"] < 0.01 and out["fractions"]["dpc"] > 0.9
    s = make_scene(rot=(0.0, 0.01, 0.0))
    d, f = gt_inputs(s)
    sub = run(s, dataclasses.replace(cfg, derotation="subtract"), d, f)
    exact = run(s, cfg, d, f)  # the default is the exact homography de-rotation
    assert cfg.derotation == "homography"
    assert exact["terms"]["dpc"] < 0.01 and exact["fractions"]["dpc"] > 0.9
    assert sub["terms"]["dpc"] > 5 * exact["terms"]["dpc"]
    assert sub["fractions"]["dpc"] < 0.5 * exact["fractions"]["dpc"]  # the 0.2 outlier mask drops most


@pytest.mark.parametrize("switch", ["cgdc", "dpc", "bsca", "normal"])
def test_switch_off_gives_exact_zero(switch):
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    flow = flow * 1.03  # make every CPG loss non-zero (but below the outlier thresholds) when on
    disps = {0: disps[0] * 1.02}
    pseudo = scene["depth"] * (1 + 0.2 * torch.rand_like(scene["depth"]))
    on = LossConfig(normal_weight=0.1)
    out_on = run(scene, on, disps, flow, pseudo_depth=pseudo)
    assert out_on["terms"][switch] > 0
    off = dataclasses.replace(on, **({switch: False} if switch != "normal" else {"normal_weight": 0.0}))
    out_off = run(scene, off, disps, flow, pseudo_depth=pseudo)
    assert out_off["terms"][switch].item() == 0.0


def test_schedule_disables_cpg_in_warmup_and_dpc_until_two_thirds():
    assert cpg_schedule(0, 30) == (False, False)
    assert cpg_schedule(1, 30) == (True, False)
    # the release: DPC from the first epoch e > 2N/3 (0-based): 21 of 30, 7 of 10, 61 of 90
    assert cpg_schedule(20, 30) == (True, False)
    assert cpg_schedule(21, 30) == (True, True)
    assert [dpc_start_epoch(n) for n in (30, 10, 90)] == [21, 7, 61]
    assert cpg_schedule(6, 10) == (True, False) and cpg_schedule(7, 10) == (True, True)
    assert dpc_start_epoch(30, start_epoch=3) == 3 and cpg_schedule(3, 30, start_epoch=3) == (True, True)
    assert cpg_schedule(0, 30, warmup_epochs=0, start_epoch=0) == (True, True)
    assert dpc_start_epoch(None) == 0
    with pytest.raises(ValueError, match="dpc_start_epoch"):
        dpc_start_epoch(30, start_epoch=-1)
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    out = run(scene, LossConfig(), {0: disps[0] * 1.2}, flow + 0.3, cpg_on=False, dpc_on=False)
    assert all(out["terms"][k].item() == 0.0 for k in ("cgdc", "dpc", "bsca"))
    out = run(scene, LossConfig(), {0: disps[0] * 1.2}, flow + 0.3, cpg_on=True, dpc_on=False)
    assert out["terms"]["dpc"].item() == 0.0 and out["terms"]["cgdc"] > 0


@pytest.mark.parametrize("case", ["t_zero", "flow_zero", "empty"])
def test_degenerate_inputs_finite_losses_and_gradients(case):
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    if case == "t_zero":
        for k in scene["poses"]:
            scene["poses"][k][:, :3, 3] = 0
    if case == "flow_zero":
        for k in scene["poses"]:
            scene["poses"][k] = torch.eye(4).expand(2, 4, 4).clone()
        flow = torch.zeros_like(flow)
    disp = disps[0].clone().requires_grad_()
    flow = flow.clone().requires_grad_()
    poses = {k: v.clone().requires_grad_() for k, v in scene["poses"].items()}
    cfg = LossConfig()
    if case == "empty":
        cfg = LossConfig(cgdc_outlier=0.0, dpc_outlier=0.0, bsca_outlier=0.0)
    out = dcpi_objective(scene["frames"], scene["frame_ids"], {0: disp}, poses, scene["K"], cfg, flow=flow)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    for tnsr in [disp, flow, *poses.values()]:
        assert tnsr.grad is None or torch.isfinite(tnsr.grad).all()
    if case == "empty":
        assert all(out["terms"][k].item() == 0.0 for k in ("cgdc", "dpc", "bsca"))


def test_gradient_routing_defaults_follow_the_paper():
    """F^O gets gradient only from L_b; with bsca off it gets none."""
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    flow = (flow + 0.2).requires_grad_()
    disp = (disps[0] * 1.05).requires_grad_()
    cfg = LossConfig(bsca=False)
    out = dcpi_objective(scene["frames"], scene["frame_ids"], {0: disp}, scene["poses"], scene["K"], cfg, flow=flow)
    out["loss"].backward()
    assert flow.grad is None and disp.grad.abs().sum() > 0
    flow.grad = None
    out = dcpi_objective(scene["frames"], scene["frame_ids"], {0: disp}, scene["poses"], scene["K"], LossConfig(), flow=flow)
    out["terms"]["bsca"].backward()
    assert flow.grad.abs().sum() > 0
    flow.grad = None
    out = dcpi_objective(scene["frames"], scene["frame_ids"], {0: disp}, scene["poses"], scene["K"], LossConfig(), flow=flow)
    (out["terms"]["cgdc"] + out["terms"]["dpc"]).backward()
    assert flow.grad is None


def test_pose_gradient_in_cgdc_is_on_by_default_and_can_be_detached():
    """By default L_c reaches the pose through D^G (as in the official release); with
    ``cgdc_grad=["depth"]`` only the depth gets its gradient (the variant of the ablation)."""
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    disp = (disps[0] * 1.05).requires_grad_()
    for grad, pose_moves in ((None, True), (["depth"], False)):
        T = scene["poses"][1].clone().requires_grad_()
        poses = {**scene["poses"], 1: T}
        cfg = LossConfig() if grad is None else LossConfig(cgdc_grad=grad)
        disp.grad = None
        out = dcpi_objective(scene["frames"], scene["frame_ids"], {0: disp}, poses, scene["K"], cfg, flow=flow + 0.2)
        out["terms"]["cgdc"].backward()
        assert disp.grad.abs().sum() > 0
        assert (T.grad is not None and bool(T.grad.abs().sum() > 0)) == pose_moves, grad


def test_relative_error_definitions():
    dg = torch.tensor([[[[2.0, 9.0, 1.0]]]])
    dc = torch.tensor([[[[1.0, 2.0, 1.0]]]])
    valid = torch.ones_like(dg, dtype=torch.bool)
    r = cgdc_loss(dg, dc, valid, outlier=2.0)
    assert r.mask.tolist() == [[[[True, False, True]]]]  # 3.5 >= 2 is an outlier
    assert r.loss.item() == pytest.approx(0.5)
    r = dpc_loss(torch.tensor([[[[1.1, 0.0]]]]), torch.tensor([[[[1.0, 0.0]]]]), valid[..., :2], outlier=0.2)
    assert r.mask.tolist() == [[[[True, False]]]] and r.loss.item() == pytest.approx(0.1)
    fo = torch.tensor([[[[2.0]], [[2.0]]]])
    fr = torch.tensor([[[[2.5]], [[2.0]]]])
    r = bsca_loss(fr, fo, valid[..., :1], outlier=0.5)
    assert r.loss.item() == pytest.approx(0.125)


def _flip_scene(scene):
    W = scene["frames"].shape[-1]
    S = torch.diag(torch.tensor([-1.0, 1, 1, 1]))
    return {
        "frames": scene["frames"].flip(-1),
        "K": geo.flip_intrinsics(scene["K"], W),
        "depth": scene["depth"].flip(-1),
        "poses": {k: S @ v @ S for k, v in scene["poses"].items()},
        "frame_ids": scene["frame_ids"],
    }


@pytest.mark.parametrize("derotation,dpc_outlier", [("subtract", 0.2), ("homography", None)])
def test_loss_invariant_under_horizontal_flip(derotation, dpc_outlier):
    """Flipping the images, K (cx -> W-1-cx), the depth, the flow (u -> -u) and mirroring the
    motion leaves every loss term unchanged. (With the homography de-rotation one of 12k pixels
    sits at the 0.2 DPC outlier threshold and flips with float rounding, so that case is checked
    without the DPC mask.)"""
    scene = make_scene(H=64, W=96)
    disps, flow = gt_inputs(scene, scales=3)
    disps = {s: d * (1 + 0.1 * torch.sin(torch.arange(d.shape[-1]) / 3.0)) for s, d in disps.items()}
    flow = flow + 0.3 * torch.cos(torch.arange(flow.shape[-2])[:, None] / 5.0)
    pseudo = scene["depth"] * (1 + 0.1 * torch.cos(torch.arange(96) / 7.0))
    cfg = LossConfig(normal_weight=0.1, derotation=derotation, dpc_outlier=dpc_outlier)
    a = run(scene, cfg, disps, flow, pseudo_depth=pseudo)
    fs = _flip_scene(scene)
    fflow = flow.flip(-1) * torch.tensor([-1.0, 1.0])[None, :, None, None]
    b = run(fs, cfg, {s: d.flip(-1) for s, d in disps.items()}, fflow, pseudo_depth=pseudo.flip(-1))
    for k in a["terms"]:
        assert a["terms"][k] > 0 or k == "normal"
        torch.testing.assert_close(a["terms"][k], b["terms"][k], rtol=2e-4, atol=1e-6, msg=k)


def _pose_vec_grad(scene, loss_name, **cfg_kw):
    """Gradient of one CPG term w.r.t. the raw pose vector [axis-angle, t] of frame +1 (what a
    PoseNet outputs), plus the term's value."""
    disps, flow = gt_inputs(scene)
    T1 = scene["poses"][1]
    vec = torch.cat([rotation_matrix_to_axis_angle(T1[:, :3, :3]), T1[:, :3, 3]], 1).requires_grad_()
    poses = {**scene["poses"], 1: geo.pose_vec2mat(vec)}
    on = {k: k == loss_name for k in ("cgdc", "dpc", "bsca")}
    cfg = LossConfig(**on, dpc_outlier=None, **cfg_kw)
    W = flow.shape[-1]
    disp = disps[0] * (1 + 0.1 * torch.sin(torch.arange(W) / 3.0))
    out = dcpi_objective(scene["frames"], scene["frame_ids"], {0: disp}, poses, scene["K"], cfg,
                         flow=flow + 0.3 * torch.cos(torch.arange(flow.shape[-2])[:, None] / 5.0))
    term = out["terms"][loss_name]
    assert term > 0
    if term.requires_grad:
        term.backward()
    return (torch.zeros_like(vec) if vec.grad is None else vec.grad), term.detach()


@pytest.mark.parametrize("loss_name,key", [("cgdc", "cgdc_grad"), ("dpc", "dpc_grad")])
def test_pose_routing_tz_only_full_or_none(loss_name, key):
    """``pose_tz`` (the release's L_c): gradient only into t_z, none into the rotation or t_x,
    t_y; ``pose``: the full T; no pose entry: nothing. The loss value is the same in all three."""
    scene = make_scene()
    g_full, v_full = _pose_vec_grad(scene, loss_name, **{key: ["depth", "pose"]})
    g_tz, v_tz = _pose_vec_grad(scene, loss_name, **{key: ["depth", "pose_tz"]})
    g_none, v_none = _pose_vec_grad(scene, loss_name, **{key: ["depth"]})
    assert v_full == v_tz == v_none
    assert (g_tz[:, :5] == 0).all() and (g_tz[:, 5].abs() > 0).all()
    assert g_full[:, :5].abs().sum() > 0  # the full T reaches the rotation and t_x, t_y
    torch.testing.assert_close(g_tz[:, 5], g_full[:, 5])  # the same t_z gradient
    assert (g_none == 0).all()


def test_bsca_flow_only_detaches_rigid_flow():
    """``bsca_grad=[flow]`` (the release's L_b): only the FlowNet's flow gets L_b's gradient."""
    scene = make_scene()
    disps, flow = gt_inputs(scene)
    for grad, rigid_moves in ((["depth", "pose", "flow"], True), (["flow"], False)):
        disp = (disps[0] * 1.05).requires_grad_()
        fo = (flow + 0.2).requires_grad_()
        T = scene["poses"][1].clone().requires_grad_()
        cfg = LossConfig(cgdc=False, dpc=False, bsca_grad=grad)
        out = dcpi_objective(scene["frames"], scene["frame_ids"], {0: disp}, {**scene["poses"], 1: T}, scene["K"],
                             cfg, flow=fo)
        out["terms"]["bsca"].backward()
        assert fo.grad.abs().sum() > 0
        for x in (disp, T):
            assert (x.grad is not None and bool(x.grad.abs().sum() > 0)) == rigid_moves, grad


def test_grad_targets_validated():
    with pytest.raises(ValueError, match="cgdc_grad.*unknown"):
        LossConfig(cgdc_grad=["depth", "rotation"])
    with pytest.raises(ValueError, match="exclude"):
        LossConfig(dpc_grad=["pose", "pose_tz"])


def test_config_numbers_are_type_checked_at_construction():
    """A number given as a string (PyYAML reads 1e-4 without a dot as '1e-4') is an error that
    names the field when the config is built, not a TypeError inside the first training step."""
    from dcpi.losses import CPGSchedule
    from dcpi.optim import OptimConfig

    with pytest.raises(ValueError, match=r"LossConfig\.smoothness_weight: expected float, got '1e-4'"):
        LossConfig(smoothness_weight="1e-4")
    with pytest.raises(ValueError, match=r"LossConfig\.automask: expected bool"):
        LossConfig(automask=1)
    with pytest.raises(ValueError, match=r"LossConfig\.bsca_outlier: expected float or None"):
        LossConfig(bsca_outlier="0.5")
    with pytest.raises(ValueError, match=r"OptimConfig\.lr_cycle_epochs: expected int, got 3\.5"):
        OptimConfig(lr_cycle_epochs=3.5)
    with pytest.raises(ValueError, match=r"CPGSchedule\.dpc_start_epoch: expected int or None"):
        CPGSchedule(dpc_start_epoch="2")
    # a Literal field takes only the values it lists (checked at construction, not at the first use)
    with pytest.raises(ValueError, match=r"LossConfig\.triangulation: expected one of \['lsq', 'paper'\], got 'median'"):
        LossConfig(triangulation="median")
    with pytest.raises(ValueError, match=r"LossConfig\.derotation: expected one of"):
        LossConfig(derotation="none")
    # valid values pass: an int where a float is asked, None where it is admitted
    assert LossConfig(smoothness_weight=0, bsca_outlier=None).smoothness_weight == 0
    assert LossConfig(triangulation="paper", photometric_mean="valid").triangulation == "paper"
    assert OptimConfig(lr=1, pose_lr=None).lr == 1


def test_default_cpg_weight_is_the_release_value():
    assert LossConfig().cpg_weight == 0.01


def test_cosine_restarts_matches_timm_and_keeps_a_floor_per_group():
    """Our per-group schedule equals timm's CosineLRScheduler for a shared floor (the oracle),
    and anneals the pose group to its own floor (the release: 1e-5, depth 5e-6)."""
    from timm.scheduler import CosineLRScheduler

    from dcpi.optim import cosine_restarts

    def groups():
        return [{"params": [torch.nn.Parameter(torch.zeros(1))], "lr": 1e-4},
                {"params": [torch.nn.Parameter(torch.zeros(1))], "lr": 2e-4}]

    ours_opt, ref_opt = torch.optim.AdamW(groups()), torch.optim.AdamW(groups())
    ours = cosine_restarts(ours_opt, [5e-6, 5e-6], 31, 0.9)
    ref = CosineLRScheduler(ref_opt, t_initial=31, lr_min=5e-6, cycle_decay=0.9, cycle_limit=10_000, t_in_epochs=True)
    for epoch in range(1, 70):
        ours_opt.step()
        ours.step()
        ref.step(epoch)
        for a, b in zip(ours_opt.param_groups, ref_opt.param_groups, strict=True):
            assert a["lr"] == pytest.approx(b["lr"], rel=1e-9), epoch
    opt = torch.optim.AdamW(groups())
    sched = cosine_restarts(opt, [5e-6, 1e-5], 31, 0.9)
    for _ in range(30):
        opt.step()
        sched.step()
    lr_depth, lr_pose = (g["lr"] for g in opt.param_groups)
    assert 5e-6 < lr_depth < 5.5e-6 and 1e-5 < lr_pose < 1.1e-5  # last epoch of cycle 0
    with pytest.raises(ValueError, match="2 parameter groups"):
        cosine_restarts(opt, [5e-6], 31, 0.9)


def test_ssim_matches_monodepth2_definition_with_opencv_as_the_oracle():
    """Monodepth2's SSIM (why it is hand-written): 3x3 mean filter over a reflection-padded image
    (torch's ``reflect`` = OpenCV's BORDER_REFLECT_101), C1 = 0.01^2, C2 = 0.03^2, and
    (1 - SSIM) / 2 clamped to [0, 1]. The oracle recomputes it per channel in float64 with
    ``cv2.blur``; a Gaussian window (kornia's SSIM) or another border differs measurably."""
    import cv2
    import numpy as np

    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 17, 23, generator=g)
    y = (x + 0.2 * torch.randn(2, 3, 17, 23, generator=g)).clamp(0, 1)

    def oracle(border):
        out = np.empty(x.shape)
        for b in range(x.shape[0]):
            for c in range(x.shape[1]):
                a, t = x[b, c].double().numpy(), y[b, c].double().numpy()
                blur = lambda m: cv2.blur(m, (3, 3), borderType=border)
                mx, my = blur(a), blur(t)
                sx, sy, sxy = blur(a * a) - mx**2, blur(t * t) - my**2, blur(a * t) - mx * my
                s = ((2 * mx * my + 1e-4) * (2 * sxy + 9e-4)) / ((mx**2 + my**2 + 1e-4) * (sx + sy + 9e-4))
                out[b, c] = np.clip((1 - s) / 2, 0, 1)
        return torch.from_numpy(out).float()

    got = ssim_dissimilarity(x, y)
    torch.testing.assert_close(got, oracle(cv2.BORDER_REFLECT_101), atol=2e-6, rtol=0)
    # the border convention matters on the outer ring (BORDER_REFLECT repeats the edge pixel)
    assert (got - oracle(cv2.BORDER_REFLECT)).abs()[..., 0, :].max() > 1e-3


def test_box3_is_avg_pool2d():
    """eq. (2)'s 3x3 mean as shifted slices: avg_pool2d(xp, 3, 1)'s values (the same sum order, so
    equal) and gradient, also on a strided view."""
    import torch.nn.functional as F

    from dcpi.losses.photometric import box3

    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 3, 11, 17, generator=g)[:, 1].requires_grad_(True)
    gout = torch.rand(2, 3, 9, 15, generator=g)
    ours = box3(x)
    (gx,) = torch.autograd.grad(ours, x, gout)
    ref = F.avg_pool2d(x, 3, 1)
    (gref,) = torch.autograd.grad(ref, x, gout)
    assert torch.equal(ours, ref)
    torch.testing.assert_close(gx, gref, rtol=1e-6, atol=1e-7)
