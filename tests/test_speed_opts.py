"""Speed options of issue 17: the opt-in torch.compile of the networks, checked against eager on the
CPU (slow: it compiles for tens of seconds), and geometry's hand-written backwards against autograd."""

import pytest
import torch

from dcpi.models import PoseNet, create_depth_net
from dcpi.models.compile import compile_networks


def _grad_errors(grads: list[torch.Tensor], oracle: list[torch.Tensor]) -> list[float]:
    """Per parameter tensor: max |g - g64| / max |g64|."""
    return [float((g.double() - o).abs().max() / o.abs().max().clamp_min(1e-30)) for g, o in zip(grads, oracle, strict=True)]


@pytest.mark.slow
def test_compiled_networks_are_as_accurate_as_eager():
    """Compiled and eager float32 are both measured against the same networks run eagerly in
    float64. Compiled gradients may not be worse than eager's (2x, or 1e-4 of the tensor's largest
    entry, whichever is larger); outputs and poses agree with float64 to 1e-5.

    Why not compiled against eager directly: train-mode BatchNorm's backward is a small residual of
    large sums, and eager float32 on an AVX2 AMD EPYC is off float64 by up to 16 % of a tensor's
    largest gradient entry (encoder.layer2.1.conv2), where the compiled gradients are within 5e-5.
    Eager is then the inaccurate side, so "equal to eager" is a test of the CPU, not of compile."""
    import copy

    torch.manual_seed(0)
    depth, pose = create_depth_net("resnet18"), PoseNet()
    model = torch.nn.Module()
    model.depth_net, model.pose_net = depth, pose
    x, y = torch.rand(2, 3, 64, 192), torch.rand(2, 3, 64, 192)
    depth.train()
    pose.eval()
    depth64, pose64 = copy.deepcopy(depth).double(), copy.deepcopy(pose).double()
    with torch.no_grad():  # a loss with a random weight per output pixel (not a plain mean)
        weights = {s: torch.randn(d.shape, generator=torch.Generator().manual_seed(s)) for s, d in depth(x).items()}

    def run(net, dtype):
        net.zero_grad(set_to_none=True)
        out = net(x.to(dtype))
        sum((d * weights[s].to(dtype)).mean() for s, d in out.items()).backward()
        return {s: d.detach().double() for s, d in out.items()}, [p.grad.clone() for p in net.parameters()]

    out64, grad64 = run(depth64, torch.float64)
    with torch.no_grad():
        pose_64 = pose64.pose(x.double(), y.double(), 1)
    _, eager_grad = run(depth, torch.float32)
    keys = (list(depth.state_dict()), list(pose.state_dict()))
    assert compile_networks(model) == [depth, pose]
    got_out, got_grad = run(depth, torch.float32)
    with torch.no_grad():
        got_pose = pose.pose(x, y, 1)
    assert (list(depth.state_dict()), list(pose.state_dict())) == keys  # checkpoints unaffected
    for s in out64:
        torch.testing.assert_close(got_out[s], out64[s], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_pose.double(), pose_64, rtol=1e-5, atol=1e-6)
    names = [n for n, _ in depth64.named_parameters()]
    eager, compiled = _grad_errors(eager_grad, grad64), _grad_errors(got_grad, grad64)
    worse = [(n, e, c) for n, e, c in zip(names, eager, compiled, strict=True) if c > max(2 * e, 1e-4)]
    assert not worse, f"compiled gradients less accurate than eager's (name, eager, compiled): {worse[:5]}"


def _warp_grid_reference(p):
    """geometry.warp's grid as it was written before the hand-written backward (autograd)."""
    H, W = p.shape[-2:]
    un = (2.0 * p[:, 0] / max(W - 1, 1) - 1.0).clamp(-2.0, 2.0)
    vn = (2.0 * p[:, 1] / max(H - 1, 1) - 1.0).clamp(-2.0, 2.0)
    return torch.nan_to_num(torch.stack([un, vn], -1), nan=-2.0)


def _project_reference(points, K, min_depth=1e-3):
    B, _, H, W = points.shape
    x = (K @ points.reshape(B, 3, -1)).reshape(B, 3, H, W)
    z = x[:, 2:3]
    valid = z > min_depth
    z_safe = torch.where(valid, z, torch.full_like(z, min_depth))
    return x[:, :2] / z_safe, valid


def test_hand_written_geometry_backwards_equal_autograd_bit_for_bit():
    """geometry.warp (its sampling grid has a hand-written backward) and geometry.project against
    the autograd formulation, including NaN, infinite, out-of-range and exactly-on-the-clamp
    positions and points behind the camera: values and gradients, bit for bit."""
    from dcpi import geometry as geo

    g = torch.Generator().manual_seed(3)
    H, W = 12, 21
    base = geo.pixel_grid(2, H, W)
    p0 = torch.rand(2, 2, H, W, generator=g) * torch.tensor([W * 1.6, H * 1.6]).reshape(1, 2, 1, 1) - 4
    p0[0, 0, 0, :4] = torch.tensor([float("nan"), float("inf"), -float("inf"), 1e30])
    p0[1, 0, 3, 3] = 1.5 * (W - 1)  # 2 u / (W-1) - 1 == 2: exactly on the clamp's bound
    p0[1, 1, 4, 4] = -0.5 * (H - 1)  # exactly -2
    flow0 = p0 - base
    image = torch.rand(2, 3, H, W, generator=g)
    gw = torch.rand(2, 3, H, W, generator=g)

    def reference(image, flow):
        return geo.sample(image, _warp_grid_reference(base + flow))

    def warped(image, flow):
        return geo.warp(image, flow, with_in_bounds=False)[0]

    res = []
    for fn in (reference, warped):
        flow = flow0.clone().requires_grad_(True)
        out = fn(image, flow)
        out.backward(gw)
        res.append((out.detach(), flow.grad))
    assert torch.equal(res[0][0], res[1][0]) and torch.equal(res[0][1], res[1][1])
    with torch.no_grad():  # the no-gradient path
        assert torch.equal(warped(image, flow0), res[0][0])

    pts0 = torch.randn(2, 3, H, W, generator=g)
    pts0[:, 2] += 1.0  # most in front of the camera, some behind or at z = 0
    pts0[0, 2, 0, 0] = 0.0
    K = torch.tensor([[20.0, 0, 10.2], [0, 18.0, 6.1], [0, 0, 1]]).expand(2, 3, 3).clone()
    gp = torch.randn(2, 2, H, W, generator=g)
    res = []
    for fn in (_project_reference, geo.project):
        pts = pts0.clone().requires_grad_(True)
        pix, valid = fn(pts, K)
        pix.backward(gp)
        res.append((pix.detach(), valid, pts.grad))
    for a, b in zip(*res, strict=True):
        assert torch.equal(a, b)
