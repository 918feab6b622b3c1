"""dcpi.flow.nets: RAFT with fewer correlation levels (runs at 64 px) and the weights files the flow nets load
strictly."""
from __future__ import annotations

import pytest
import torch

from dcpi.flow import FlowTraining, RAFTLevelsFlowNet, flow_predictions
from dcpi.models import DISFlowNet, RAFTFlowNet
from dcpi.models.weights import StrictLoadError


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


class _ZoomRAFT(torch.nn.Module):
    """Stands in for the torchvision RAFT inside RAFTLevelsFlowNet: the flow of a zoom by 1 + c
    about the pixel (x0, y0) of the *original* frame, written in the pixels of the image it gets."""

    def __init__(self, c: float, x0: float, y0: float, s: float) -> None:
        super().__init__()
        self.c, self.x0, self.y0, self.s = c, x0, y0, s
        self.sizes: list[tuple[int, int]] = []

    def forward(self, image1, image2, num_flow_updates=12):
        b, _, h, w = image1.shape
        self.sizes.append((h, w))
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
        # original pixel x = (x' + 0.5) / s - 0.5; the flow c (x - x0) in original pixels is s times that in these
        u = self.s * self.c * ((xs + 0.5) / self.s - 0.5 - self.x0)
        v = self.s * self.c * ((ys + 0.5) / self.s - 0.5 - self.y0)
        return [torch.stack([u, v])[None].expand(b, 2, h, w)] * num_flow_updates


@pytest.mark.parametrize(("s", "tol"), [(2.0, 1e-4), (1.5, 2e-3)])  # 1.5: antialiasing taps off-centre, < 0.001 px
def test_input_scale_runs_raft_on_resized_frames_and_returns_the_flow_in_the_frames_pixels(s, tol):
    net = RAFTLevelsFlowNet(corr_levels=3, num_flow_updates=2, input_scale=s).eval()
    net.model = _ZoomRAFT(0.05, 40.0, 20.0, s)
    x = torch.rand(2, 3, 64, 96)
    seq = flow_predictions(net, x, x)
    assert net.model.sizes == [(round(64 * s), round(96 * s))] and len(seq) == 2 and seq[-1].shape == (2, 2, 64, 96)
    ys, xs = torch.meshgrid(torch.arange(64.0), torch.arange(96.0), indexing="ij")
    want = torch.stack([0.05 * (xs - 40.0), 0.05 * (ys - 20.0)])
    err = (seq[-1][0] - want).abs()[:, 2:-2, 2:-2]  # a linear field survives the resize away from the border
    assert err.max() < tol, err.max()
    with pytest.raises(ValueError, match=r"x0.5 = 32x48"):
        RAFTLevelsFlowNet(corr_levels=3, input_scale=0.5)(x, x)
    with pytest.raises(ValueError, match="input_scale"):
        RAFTLevelsFlowNet(input_scale=0)


def test_a_flow_net_runs_in_float32_under_autocast():
    """issue #38: the trainer's mixed precision does not reach the FlowNet (the release runs RAFT in
    fp32; its flow feeds the geometry): under bf16 autocast, and given bf16 frames, RAFT returns the
    float32 flow it computes without autocast, bit for bit."""
    torch.manual_seed(0)
    net = RAFTLevelsFlowNet(corr_levels=3, num_flow_updates=2).eval()
    x = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    want = net(*x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = net(*x)
        from_bf16 = net(x[0].bfloat16(), x[1].bfloat16())
    assert got.dtype == torch.float32 and torch.equal(got, want)
    assert from_bf16.dtype == torch.float32 and torch.equal(from_bf16, net(x[0].bfloat16().float(), x[1].bfloat16().float()))
