"""Tests of dcpi.models: depth, pose and flow networks (CPU, small inputs, no downloads)."""
from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import torch

from dcpi import models as M
from dcpi.geometry import disp_to_depth
from dcpi.models.litemono import LiteMonoEncoder, lite_mono_dilations

torch.set_num_threads(2)

DEPTH_NAMES = ["resnet18", "resnet50", "diffnet", "lite-mono", "lite-mono-small", "lite-mono-tiny", "lite-mono-8m"]

# Reference totals (encoder + decoder); resnet50 is our own Monodepth2 figure (encoder without fc).
REFERENCE_PARAMS = {
    "resnet18": 14_329_236,
    "diffnet": 10_869_100,
    "lite-mono": 3_074_747,
    "lite-mono-small": 2_476_859,
    "lite-mono-tiny": 2_147_659,
    "lite-mono-8m": 8_775_851,
}


def _make(name: str, **kw) -> M.DepthNet:
    if name.startswith("lite-mono"):
        kw.setdefault("drop_path_rate", 0.0)
    return M.create_depth_net(name, **kw)


@pytest.fixture(scope="module")
def depth_nets() -> dict[str, M.DepthNet]:
    torch.manual_seed(0)
    return {n: _make(n) for n in DEPTH_NAMES}


# ----------------------------------------------------------------------------- registry
def test_registry_lists_every_name_and_rejects_unknown():
    assert M.list_depth_nets() == DEPTH_NAMES
    assert M.list_flow_nets() == ["raft_large", "raft_small", "opencv_dis"]
    with pytest.raises(ValueError) as e:
        M.create_depth_net("resnet17")
    for n in DEPTH_NAMES:
        assert n in str(e.value)
    assert "resnet17" in str(e.value)
    with pytest.raises(ValueError) as e:
        M.create_flow_net("pwcnet")
    for n in M.list_flow_nets():
        assert n in str(e.value)


def test_classes_are_registered_types():
    assert isinstance(M.create_depth_net("lite-mono-tiny"), M.LiteMono)
    assert M.create_depth_net("lite-mono-tiny").variant == "lite-mono-tiny"
    assert isinstance(M.create_flow_net("opencv_dis"), M.DISFlowNet)


# ----------------------------------------------------------------------------- depth nets
@pytest.mark.parametrize("name", DEPTH_NAMES)
def test_depth_output_shapes_and_ranges(depth_nets, name):
    # Train mode (BatchNorm on batch statistics): with random weights and BN's initial running
    # statistics, eval-mode activations of the deep encoders grow until the sigmoid saturates to
    # exactly 0/1 in float32, which says nothing about the network.
    net = depth_nets[name].train()
    expected_scales = 3 if name.startswith("lite-mono") else 4
    assert net.num_scales == expected_scales
    for (h, w), b in (((64, 128), 2), ((96, 160), 1)):
        with torch.no_grad():
            out = net(torch.rand(b, 3, h, w))
        assert sorted(out) == list(range(expected_scales))
        for s, d in out.items():
            assert d.shape == (b, 1, h // 2**s, w // 2**s), (name, s, d.shape)
            assert torch.isfinite(d).all()
            assert (d > 0).all() and (d < 1).all()
    net.eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 96))
    assert all(((d >= 0) & (d <= 1)).all() for d in out.values())


def test_disp_to_depth_monodepth2_scaling():
    disp = torch.tensor([0.0, 0.5, 1.0])
    scaled, depth = disp_to_depth(disp, 0.1, 100.0)
    assert torch.allclose(scaled, torch.tensor([0.01, 0.01 + 0.5 * 9.99, 10.0]))
    assert torch.allclose(depth, 1.0 / scaled)
    assert depth[0].item() == pytest.approx(100.0) and depth[2].item() == pytest.approx(0.1)


@pytest.mark.parametrize("name", list(REFERENCE_PARAMS))
def test_parameter_counts_within_3_percent(depth_nets, name):
    n = M.count_parameters(depth_nets[name])
    ref = REFERENCE_PARAMS[name]
    assert abs(n - ref) / ref < 0.03, (name, n, ref)


def test_exact_parameter_counts_of_cnn_backbones(depth_nets):
    # ResNet-18 and DIFFNet reproduce the reference figures exactly.
    assert M.count_parameters(depth_nets["resnet18"]) == 14_329_236
    assert M.count_parameters(depth_nets["resnet18"].encoder) == 11_176_512
    assert M.count_parameters(depth_nets["diffnet"]) == 10_869_100
    assert M.count_parameters(depth_nets["diffnet"].decoder) == 1_306_840


def test_diffnet_encoder_uses_difnet_fuse_upsampling(depth_nets):
    ups = [m for m in depth_nets["diffnet"].encoder.modules() if isinstance(m, torch.nn.Upsample)]
    assert ups and all(m.mode == "bilinear" and m.align_corners for m in ups)
    nearest = M.DIFFNet(fuse_upsample="nearest")
    assert all(m.mode == "nearest" for m in nearest.encoder.modules() if isinstance(m, torch.nn.Upsample))
    with pytest.raises(ValueError):
        M.DIFFNet(fuse_upsample="bicubic")
    with pytest.raises(ValueError) as e:
        M.LiteMono(variant="lite-mono-huge")
    assert "lite-mono-tiny" in str(e.value)


def _check_all_grads(net: torch.nn.Module, min_nonzero_frac: float = 1.0) -> None:
    names = [n for n, p in net.named_parameters() if p.requires_grad]
    assert names
    none = [n for n, p in net.named_parameters() if p.grad is None]
    assert not none, f"no gradient for {none[:10]}"
    nonfinite = [n for n, p in net.named_parameters() if not torch.isfinite(p.grad).all()]
    assert not nonfinite
    zero = [n for n, p in net.named_parameters() if not p.grad.abs().sum() > 0]
    assert 1 - len(zero) / len(names) >= min_nonzero_frac, f"zero gradient for {zero[:10]}"


@pytest.mark.parametrize("name", DEPTH_NAMES)
def test_gradient_reaches_every_depth_parameter(depth_nets, name):
    net = depth_nets[name].train()
    net.zero_grad(set_to_none=True)
    torch.manual_seed(1)
    out = net(torch.rand(2, 3, 64, 128))
    sum(d.sum() for d in out.values()).backward()
    _check_all_grads(net)
    net.zero_grad(set_to_none=True)
    net.eval()


@pytest.mark.parametrize("name", ["resnet18", "diffnet", "lite-mono-tiny"])
@pytest.mark.parametrize("size", [(64, 120), (72, 128), (50, 64)])
def test_input_not_divisible_by_32_is_rejected(depth_nets, name, size):
    h, w = size
    with pytest.raises(ValueError) as e:
        depth_nets[name](torch.rand(1, 3, h, w))
    bad = h if h % 32 else w
    assert str(bad) in str(e.value) and "32" in str(e.value)


def test_lite_mono_dilation_rule():
    enc = LiteMonoEncoder("lite-mono", drop_path_rate=0.0)
    # the official tables at the official resolutions, no clamping
    assert [[d[0] for d in s] for s in enc.effective_dilations(192, 640)] == lite_mono_dilations("lite-mono", "192x640")
    assert [[d[0] for d in s] for s in enc.effective_dilations(320, 1024)] == [[1, 2, 5], [1, 2, 5], [1, 2, 5, 1, 2, 5, 2, 4, 10]]
    assert enc.table_for(256, 832) == "192x640"
    # lite-mono-8m keeps the small table at 320x1024, as in the release
    enc8 = LiteMonoEncoder("lite-mono-8m", drop_path_rate=0.0)
    assert [[d[0] for d in s] for s in enc8.effective_dilations(320, 1024)] == lite_mono_dilations("lite-mono-8m", "192x640")
    # small inputs: dilations never reach the feature-map size (stage 3 of 64x128 is 4x8)
    dil = enc.effective_dilations(64, 128)
    for i, stage in enumerate(dil):
        h, w = 64 // 2 ** (i + 2), 128 // 2 ** (i + 2)
        assert all(dh <= max(1, h - 1) and dw <= max(1, w - 1) for dh, dw in stage)
    assert dil[2][-1] == (3, 6)
    with pytest.raises(ValueError):
        LiteMonoEncoder("lite-mono", dilations="640x192")


def test_lite_mono_forced_table_changes_output():
    torch.manual_seed(0)
    a = M.LiteMono("lite-mono-tiny", drop_path_rate=0.0, dilations="192x640").eval()
    b = M.LiteMono("lite-mono-tiny", drop_path_rate=0.0, dilations="320x1024").eval()
    b.load_state_dict(a.state_dict())
    # layer scale 1e-6 hides the blocks at init; enlarge it so the dilation matters
    for net in (a, b):
        for n, p in net.named_parameters():
            if n.endswith("gamma"):
                p.data.fill_(1.0)
    x = torch.rand(1, 3, 192, 320)
    with torch.no_grad():
        assert not torch.allclose(a(x)[0], b(x)[0])


# ----------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("name", ["resnet18", "diffnet", "lite-mono-tiny"])
def test_checkpoint_roundtrip_via_weights_path(depth_nets, name, tmp_path, caplog):
    net = depth_nets[name].eval()
    path = tmp_path / f"{name}.pth"
    torch.save(net.state_dict(), path)
    x = torch.rand(1, 3, 64, 96)
    with caplog.at_level(logging.INFO, logger="dcpi.models"):
        other = _make(name, weights_path=str(path)).eval()
    rep = other.load_report
    assert rep is not None and rep.complete and not rep.unexpected
    assert len(rep.matched) == len(net.state_dict())
    assert "matched" in caplog.text
    with torch.no_grad():
        ref = net(x)
        got = other(x)
    assert all(torch.equal(ref[s], got[s]) for s in ref)
    # a Lightning-style wrapped checkpoint with a prefix loads too
    torch.save({"state_dict": {f"depth_net.{k}": v for k, v in net.state_dict().items()}, "epoch": 3}, path)
    third = _make(name, weights_path=str(path)).eval()
    assert third.load_report.complete
    with torch.no_grad():
        assert torch.equal(third(x)[0], ref[0])


def test_weights_path_reports_missing_and_unexpected(tmp_path):
    # an ImageNet-classifier-style ResNet-18 state dict: encoder keys match, decoder missing, fc unexpected
    import torchvision

    tv = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18_imagenet.pth"
    torch.save(tv.state_dict(), path)
    net = M.ResNet18DepthNet(weights_path=str(path))
    rep = net.load_report
    assert set(rep.unexpected) == {"fc.weight", "fc.bias"}
    assert rep.missing and all(k.startswith("decoder.") for k in rep.missing)
    assert all(k.startswith("encoder.") for k in rep.matched)
    assert torch.equal(net.encoder.conv1.weight, tv.conv1.weight)
    # wrong shapes are reported, not loaded
    sd = {"encoder.conv1.weight": torch.zeros(64, 4, 7, 7)}
    torch.save(sd, path)
    net2 = M.ResNet18DepthNet(weights_path=str(path))
    assert net2.load_report.mismatched == ["encoder.conv1.weight"]
    with pytest.raises(FileNotFoundError):
        M.ResNet18DepthNet(weights_path=str(tmp_path / "nope.pth"))


# ----------------------------------------------------------------------------- offline pretrained
def _boom(*args, **kwargs):
    raise OSError("[Errno -2] Name or service not known (simulated offline)")


@pytest.fixture
def offline(monkeypatch) -> list[str]:
    """Every download fails as offline; returns the list of what each attempted download was for.

    It patches our own seam, :func:`dcpi.models.weights.fetch_pretrained` (the single place a
    download happens), not timm's or torchvision's internals. The seam is not called: a network
    whose pretrained path bypassed it would download for real (and the test checks it was used).
    """
    import dcpi.models.weights as W

    calls: list[str] = []

    def fetch(fn, what):
        calls.append(what)
        _boom()

    monkeypatch.setattr(W, "fetch_pretrained", fetch)
    return calls


@pytest.mark.parametrize("factory, downloads", [
    (lambda: M.create_depth_net("resnet18", pretrained=True), ["torchvision resnet18"]),
    (lambda: M.create_depth_net("resnet50", pretrained=True), ["torchvision resnet50"]),
    (lambda: M.create_depth_net("diffnet", pretrained=True), ["timm hrnet_w18.ms_in1k"]),
    (lambda: M.create_depth_net("lite-mono", pretrained=True), []),  # no download exists: said at once
    (lambda: M.PoseNet(pretrained=True), ["torchvision resnet18"]),
    (lambda: M.create_flow_net("raft_small", weights="C_T_V2"), ["torchvision raft_small C_T_V2"]),
], ids=["resnet18", "resnet50", "diffnet", "lite-mono", "posenet", "raft_small"])
def test_offline_pretrained_gives_clear_error(offline, factory, downloads):
    with pytest.raises(RuntimeError) as e:
        factory()
    msg = str(e.value)
    assert "weights_path" in msg
    assert "download" in msg
    # every download went through the seam (one that bypassed it would not be seen here)
    assert len(offline) == len(downloads)
    assert all(what.startswith(want) for what, want in zip(offline, downloads, strict=True)), offline
    if downloads:
        assert "simulated offline" in msg and offline[0] in msg


def test_unknown_lite_mono_variant_is_one_clear_value_error():
    for make in (lambda: M.LiteMono(variant="bogus"), lambda: M.LiteMono(variant="bogus", pretrained=True)):
        with pytest.raises(ValueError) as e:
            make()
        msg = str(e.value)
        assert "'bogus'" in msg and all(v in msg for v in M.LITE_MONO_VARIANTS)
        assert e.value.__cause__ is None and e.value.__context__ is None
    with pytest.raises(ValueError) as e:
        M.create_depth_net("bogus")
    assert "'bogus'" in str(e.value) and all(n in str(e.value) for n in M.list_depth_nets())


# ----------------------------------------------------------------------------- pose net
@pytest.fixture(scope="module")
def pose_net() -> M.PoseNet:
    torch.manual_seed(0)
    return M.PoseNet()


@pytest.mark.parametrize("b", [1, 3])
def test_pose_shapes_and_rigidity(pose_net, b):
    net = pose_net.eval()
    t, s = torch.rand(b, 3, 64, 96), torch.rand(b, 3, 64, 96)
    with torch.no_grad():
        vec = net(t, s)
        T = net.pose(t, s, 1)
        Tm = net.pose(t, s, -1)
    assert vec.shape == (b, 6)
    for X in (T, Tm):
        assert X.shape == (b, 4, 4) and torch.isfinite(X).all()
        R = X[:, :3, :3]
        assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(b, 3, 3), atol=1e-5)
        assert torch.allclose(torch.linalg.det(R), torch.ones(b), atol=1e-5)
        assert torch.equal(X[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(b, 4))


def test_pose_conventions(pose_net):
    from dcpi.geometry import invert_pose, pose_vec2mat

    net = pose_net.eval()
    t, s = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        # frame_id > 0: the network sees (target, source)
        assert torch.allclose(net.pose(t, s, 1), pose_vec2mat(net(t, s)))
        # frame_id < 0: it sees (source, target) and the result is inverted ...
        Tm = net.pose(t, s, -1)
        assert torch.allclose(Tm, invert_pose(pose_vec2mat(net(s, t))), atol=1e-6)
        # ... i.e. the inverse of the swapped pair's forward pose
        assert torch.allclose(Tm @ net.pose(s, t, 1), torch.eye(4).expand(2, 4, 4), atol=1e-5)
        # identical frames: a finite, small (x0.01 output scaling) pose
        same = net(t, t)
        assert torch.isfinite(same).all() and same.abs().max() < 1.0
    with pytest.raises(ValueError):
        net.pose(t, s, 0)


def test_pose_gradient_reaches_every_parameter(pose_net):
    net = pose_net.train()
    net.zero_grad(set_to_none=True)
    net(torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)).sum().backward()
    _check_all_grads(net)
    net.zero_grad(set_to_none=True)
    net.eval()


def test_pose_conv1_from_imagenet_is_duplicated_and_halved(tmp_path):
    import torchvision

    tv = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(tv.state_dict(), path)
    net = M.PoseNet(weights_path=str(path))
    w = tv.conv1.weight
    assert net.encoder.conv1.weight.shape == (64, 6, 7, 7)
    assert torch.equal(net.encoder.conv1.weight, torch.cat([w, w], 1) / 2)
    assert "encoder.conv1.weight" in net.load_report.adapted
    # a saved PoseNet reloads exactly
    torch.save(net.state_dict(), path)
    again = M.PoseNet(weights_path=str(path)).eval()
    assert again.load_report.complete
    x, y = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.equal(again(x, y), net.eval()(x, y))


# ----------------------------------------------------------------------------- flow nets
def _textured_pair(h: int = 128, w: int = 160, seed: int = 0):
    """Source texture, target = source sampled at p + F(p) (so F is F_{t->s}), GT flow (2,H,W)."""
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.random((h // 8, w // 8)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    img = base + 2.0 * (fine - fine.mean())
    img = (img - img.min()) / (img.max() - img.min()) * 0.8 + 0.1
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    u = 2.0 + 1.5 * np.sin(2 * np.pi * y / h + 0.3) * np.cos(2 * np.pi * x / w)
    v = -1.0 + 1.0 * np.cos(2 * np.pi * x / w + 0.5)
    tgt = cv2.remap(img, x + u, y + v, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    gx = cv2.Sobel(tgt, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(tgt, cv2.CV_32F, 0, 1)
    grad = np.hypot(gx, gy)
    mask = np.zeros((h, w), bool)
    mask[8:-8, 8:-8] = True
    mask &= grad > np.median(grad)

    def rgb(a):
        return torch.from_numpy(np.repeat(a[None], 3, 0)).float()[None]

    return rgb(tgt), rgb(img), np.stack([u, v]), mask


@pytest.mark.parametrize("preset", ["fast", "medium"])
def test_dis_prior_accuracy_on_analytic_pair(preset):
    tgt, src, gt, mask = _textured_pair()
    net = M.create_flow_net("opencv_dis", preset=preset)
    assert not net.trainable and not list(net.parameters())
    flow = net(tgt, src)
    assert flow.shape == (1, 2, 128, 160) and flow.dtype == torch.float32
    epe = np.hypot(*(flow[0].numpy() - gt))
    assert np.median(epe[mask]) <= 1.0
    # the test discriminates: zero flow or the wrong direction is far off
    assert np.median(np.hypot(*gt)[mask]) > 1.0
    assert np.median(np.hypot(*(-flow[0].numpy() - gt))[mask]) > 1.0


def test_dis_batch_and_refiner_identity_at_init():
    t0, s0, _, _ = _textured_pair(seed=0)
    t1, s1, _, _ = _textured_pair(seed=1)
    tgt, src = torch.cat([t0, t1]), torch.cat([s0, s1])
    plain = M.DISFlowNet(preset="fast")
    ref = M.DISFlowNet(preset="fast", refine=True)
    assert ref.trainable and not plain.trainable
    prior = plain(tgt, src)
    assert prior.shape == (2, 2, 128, 160)
    assert torch.equal(prior[1:], plain(t1, s1))
    out = ref(tgt, src)
    assert torch.equal(out, prior)
    # the refiner is trainable: its output layer receives a gradient
    out.sum().backward()
    assert ref.refiner.head.weight.grad is not None and ref.refiner.head.weight.grad.abs().sum() > 0
    # frozen: no grad, eval mode
    ref.set_trainable(False)
    ref.train()
    assert not ref.training and not ref.trainable
    assert not ref(tgt, src).requires_grad


@pytest.fixture(scope="module")
def raft_small() -> M.RAFTFlowNet:
    torch.manual_seed(0)
    return M.create_flow_net("raft_small", weights=None, num_flow_updates=2)


def test_raft_pads_and_unpads(raft_small):
    assert not raft_small.trainable and not raft_small.training
    t, s = torch.rand(1, 3, 130, 150), torch.rand(1, 3, 130, 150)
    flow = raft_small(t, s)
    assert flow.shape == (1, 2, 130, 150)
    assert torch.isfinite(flow).all() and not flow.requires_grad
    # the padding is replicate-symmetric: a multiple-of-8 input is left as is
    t8, s8 = t[..., :128, :144], s[..., :128, :144]
    with torch.no_grad():
        direct = raft_small.model(t8 * 2 - 1, s8 * 2 - 1, num_flow_updates=2)[-1]
    assert torch.allclose(raft_small(t8, s8), direct)


@pytest.mark.parametrize("size", [(100, 160), (160, 127)])
def test_raft_rejects_small_inputs(raft_small, size):
    with pytest.raises(ValueError) as e:
        raft_small(torch.rand(1, 3, *size), torch.rand(1, 3, *size))
    assert "128" in str(e.value) and f"{size[0]}x{size[1]}" in str(e.value)


def test_raft_weight_names_validated_and_trainable_switch(tmp_path):
    with pytest.raises(ValueError) as e:
        M.create_flow_net("raft_small", weights="C_T_SKHT_K_V2")
    assert "C_T_V1" in str(e.value) and "C_T_V2" in str(e.value)
    net = M.RAFTFlowNet("raft_small", weights="none", num_flow_updates=1, trainable=True)
    assert net.trainable and all(p.requires_grad for p in net.parameters())
    net.train()
    assert net.training
    assert all(not m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    path = tmp_path / "raft.pth"
    torch.save(net.model.state_dict(), path)
    other = M.RAFTFlowNet("raft_small", weights_path=str(path), num_flow_updates=1)
    assert other.load_report.complete and not other.trainable
    t, s = torch.rand(1, 3, 128, 128), torch.rand(1, 3, 128, 128)
    net.eval()
    with torch.no_grad():
        assert torch.equal(net(t, s), other(t, s))


def test_pose_init_translation_shifts_the_untrained_prediction_exactly():
    """``init_translation`` replaces the translation bias of the last layer (before its 0.01
    scale): the untrained t is the weights' part plus exactly that vector, the rotation is
    unchanged, and the source-before-target pose is still the inverse."""
    torch.manual_seed(0)
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    torch.manual_seed(1)
    plain = M.PoseNet().eval()
    torch.manual_seed(1)
    moved = M.PoseNet(init_translation=[0.0, 0.0, -0.05]).eval()
    with torch.no_grad():
        Tp, Tm = plain.pose(a, b, 1), moved.pose(a, b, 1)
        back = moved.pose(b, a, -1)
    torch.testing.assert_close(Tm[:, :3, :3], Tp[:, :3, :3])
    weights_part = Tp[:, :3, 3] - 0.01 * plain.decoder.pose2.bias[3:].detach()
    torch.testing.assert_close(Tm[:, :3, 3] - weights_part, torch.tensor([[0.0, 0.0, -0.05]] * 2), atol=1e-6, rtol=0)
    torch.testing.assert_close(back @ Tm, torch.eye(4).expand(2, 4, 4), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="init_translation"):
        M.PoseNet(init_translation=[0.0, -0.05])
