"""Ground-truth tests of dcpi.geometry (analytic geometry and OpenCV as independent oracles)."""
import math

import cv2
import numpy as np
import pytest
import torch

from dcpi import geometry as g


def _K(B, H, W, gen, dtype=torch.float64):
    fx = 0.58 * W * (1 + 0.1 * torch.rand(B, generator=gen, dtype=dtype))
    fy = 1.92 * H * (1 + 0.1 * torch.rand(B, generator=gen, dtype=dtype))
    cx = (W - 1) / 2 + 3 * (torch.rand(B, generator=gen, dtype=dtype) - 0.5)
    cy = (H - 1) / 2 + 3 * (torch.rand(B, generator=gen, dtype=dtype) - 0.5)
    K = torch.zeros(B, 3, 3, dtype=dtype)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fy, cx, cy, 1
    return K


def _forward_pose(B, gen, dtype=torch.float64, max_rot_deg=5.0):
    """R up to max_rot_deg, t mostly forward (0.5-2 m) with lateral parts.

    Under our convention X_s = R X_t + t with the source frame *after* forward motion,
    a static point gets closer: t_3 < 0.
    """
    axis = torch.randn(B, 3, generator=gen, dtype=dtype)
    axis = axis / axis.norm(dim=1, keepdim=True)
    ang = math.radians(max_rot_deg) * torch.rand(B, 1, generator=gen, dtype=dtype)
    fwd = 0.5 + 1.5 * torch.rand(B, generator=gen, dtype=dtype)
    lat = 0.1 * (torch.rand(B, 2, generator=gen, dtype=dtype) - 0.5) * fwd[:, None]
    t = torch.cat([lat, -fwd[:, None]], 1)
    return g.pose_vec2mat(torch.cat([axis * ang, t], 1))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def test_project_backproject_roundtrip(gen):
    B, H, W = 3, 17, 29
    K = _K(B, H, W, gen)
    D = 1 + 79 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    pix, valid = g.project(g.backproject(D, K), K)
    assert valid.all()
    torch.testing.assert_close(pix, g.pixel_grid(B, H, W, dtype=torch.float64), atol=1e-9, rtol=0)
    eye = torch.eye(4, dtype=torch.float64).expand(B, 4, 4)
    flow, valid = g.rigid_flow(D, K, eye)
    assert valid.all() and flow.abs().max() < 1e-9


def test_pose_vec2mat_and_inverse(gen):
    vec = torch.randn(5, 6, generator=gen, dtype=torch.float64) * 0.3
    T = g.pose_vec2mat(vec)
    R = T[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(5, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(5, dtype=torch.float64))
    # Rodrigues against OpenCV
    for i in range(5):
        Rcv, _ = cv2.Rodrigues(vec[i, :3].numpy())
        np.testing.assert_allclose(R[i].numpy(), Rcv, atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 3].numpy(), vec[:, 3:].numpy())
    torch.testing.assert_close(g.invert_pose(T) @ T, torch.eye(4, dtype=torch.float64).expand(5, 4, 4))


def test_rigid_flow_matches_cv2_projectPoints(gen):
    B, H, W = 4, 24, 40
    K = _K(B, H, W, gen)
    D = 2 + 60 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    vec = torch.cat([0.05 * torch.randn(B, 3, generator=gen, dtype=torch.float64),
                     0.5 * torch.randn(B, 3, generator=gen, dtype=torch.float64)], 1)
    T = g.pose_vec2mat(vec)
    flow, valid = g.rigid_flow(D.float(), K.float(), T.float())
    assert valid.all()
    pts = g.backproject(D, K)
    grid = g.pixel_grid(B, H, W, dtype=torch.float64)
    for b in range(B):
        obj = pts[b].reshape(3, -1).T.numpy()
        img, _ = cv2.projectPoints(obj, vec[b, :3].numpy(), vec[b, 3:].numpy(), K[b].numpy(), None)
        ps = img.reshape(-1, 2).T.reshape(2, H, W)
        expected = ps - grid[b].numpy()
        # float32 end to end; pixel coordinates here are < 200 px, where float32 resolves 1e-5 px
        assert np.abs(flow[b].double().numpy() - expected).max() <= 1e-4


def test_rigid_flow_float64_within_1e4_px(gen):
    """The same comparison in float64 meets the 1e-4 px requirement everywhere."""
    B, H, W = 3, 30, 50
    K = _K(B, H, W, gen)
    D = 1 + 79 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    vec = torch.cat([0.05 * torch.randn(B, 3, generator=gen, dtype=torch.float64),
                     0.5 * torch.randn(B, 3, generator=gen, dtype=torch.float64)], 1)
    vec[:, 5] = -vec[:, 5].abs()
    flow, valid = g.rigid_flow(D, K, g.pose_vec2mat(vec))
    pts = g.backproject(D, K)
    grid = g.pixel_grid(B, H, W, dtype=torch.float64)
    for b in range(B):
        img, _ = cv2.projectPoints(pts[b].reshape(3, -1).T.numpy(), vec[b, :3].numpy(),
                                   vec[b, 3:].numpy(), K[b].numpy(), None)
        exp = img.reshape(-1, 2).T.reshape(2, H, W) - grid[b].numpy()
        m = valid[b, 0].numpy()
        assert np.abs(flow[b].numpy() - exp)[:, m].max() <= 1e-4


def test_rotational_flow_equals_rigid_flow_with_zero_translation(gen):
    B, H, W = 3, 20, 36
    K = _K(B, H, W, gen)
    T = _forward_pose(B, gen)
    T[:, :3, 3] = 0
    rot, rvalid = g.rotational_flow(K, T[:, :3, :3], H, W)
    for scale in (1.0, 50.0):
        D = scale * (0.5 + torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64))
        rig, valid = g.rigid_flow(D, K, T)
        assert valid.all() and rvalid.all()
        torch.testing.assert_close(rot, rig, atol=1e-8, rtol=0)


def test_warp_identity_shift_and_mask():
    img = torch.arange(2 * 3 * 5 * 7, dtype=torch.float32).reshape(2, 3, 5, 7)
    zero = torch.zeros(2, 2, 5, 7)
    out, inb = g.warp(img, zero)
    torch.testing.assert_close(out, img)
    assert inb.all()
    shift = zero.clone()
    shift[:, 0] = 1.0  # sample one pixel to the right
    out, inb = g.warp(img, shift)
    torch.testing.assert_close(out[..., :-1], img[..., 1:])
    assert inb[..., :-1].all() and not inb[..., -1].any()
    # border padding: the last column repeats the border
    torch.testing.assert_close(out[..., -1], img[..., -1])
    # half-pixel shift = average of neighbours (bilinear, align_corners=True)
    shift[:, 0] = 0.5
    out, _ = g.warp(img, shift)
    torch.testing.assert_close(out[..., :-1], 0.5 * (img[..., 1:] + img[..., :-1]))
    # non-finite and huge flows stay finite and are flagged invalid
    bad = torch.full_like(zero, float("nan"))
    bad[:, :, 0, 0] = 1e30
    out, inb = g.warp(img, bad)
    assert torch.isfinite(out).all() and not inb.any()


def test_warp_without_in_bounds_samples_the_same_bits():
    gen = torch.Generator().manual_seed(3)
    img = torch.rand(2, 3, 12, 20, generator=gen)
    flow = (6 * torch.rand(2, 2, 12, 20, generator=gen) - 3).requires_grad_()
    out, inb = g.warp(img, flow)
    out2, none = g.warp(img, flow, with_in_bounds=False)
    assert none is None and inb is not None and not inb.all()  # some samples leave the image
    assert torch.equal(out, out2)
    (ga,) = torch.autograd.grad(out.square().sum(), flow)
    (gb,) = torch.autograd.grad(out2.square().sum(), flow)
    assert torch.equal(ga, gb) and ga.abs().sum() > 0


@pytest.mark.parametrize("method", ["lsq", "paper"])
def test_triangulate_recovers_depth_exact_flow(gen, method):
    """Random D in 1-80 m, R up to 5 deg, t mostly forward (0.5-2 m) with lateral parts.

    Run in float64 so the check measures the formula, not float32 rounding of the inputs.
    """
    B, H, W = 4, 48, 160
    K = _K(B, H, W, gen)
    D = 1 + 79 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    T = _forward_pose(B, gen)
    flow, fvalid = g.rigid_flow(D, K, T)
    Dg, valid = g.triangulate_depth(flow, K, T, method=method)
    # points behind the source camera (D < |t3| near the centre) have no image there: the
    # rigid flow of such a point is meaningless input, so only pixels seen by both count
    valid = valid & fvalid
    rel = ((Dg - D).abs() / D)[valid]
    assert rel.max() <= 1e-4
    frac = valid.float().mean().item()
    assert frac >= (0.95 if method == "lsq" else 0.90), frac


def test_triangulate_float32_tolerance(gen):
    """In float32 the input flow itself carries ~1e-5 px rounding; the relative depth error is
    about (flow error)/(parallax), so with min_parallax=0.1 px it stays below 1e-2 and the
    median below 1e-5."""
    B, H, W = 2, 96, 320
    K = _K(B, H, W, gen).float()
    D = (1 + 79 * torch.rand(B, 1, H, W, generator=gen)).float()
    T = _forward_pose(B, gen).float()
    flow, fvalid = g.rigid_flow(D, K, T)
    Dg, valid = g.triangulate_depth(flow, K, T)
    v = valid & fvalid
    rel = ((Dg - D).abs() / D)[v]
    assert v.float().mean() >= 0.95
    assert rel.max() <= 1e-2 and rel.median() <= 1e-5


def test_triangulate_agrees_with_cv2_triangulatePoints(gen):
    B, H, W = 2, 12, 20
    K = _K(B, H, W, gen)
    D = 2 + 40 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    T = _forward_pose(B, gen)
    flow, _ = g.rigid_flow(D, K, T)
    # perturb the correspondences so that the two methods must actually agree on a solution
    flow = flow + 0.002 * torch.randn(flow.shape, generator=gen, dtype=torch.float64)
    Dg, valid = g.triangulate_depth(flow, K, T)
    grid = g.pixel_grid(B, H, W, dtype=torch.float64)
    for b in range(B):
        P1 = K[b].numpy() @ np.eye(3, 4)
        P2 = K[b].numpy() @ T[b, :3, :].numpy()
        pt = grid[b].reshape(2, -1).numpy()
        ps = (grid[b] + flow[b]).reshape(2, -1).numpy()
        X = cv2.triangulatePoints(P1, P2, pt, ps)
        z = X[2] / X[3]
        m = valid[b].reshape(-1).numpy()
        # both are (differently weighted) least-squares solutions of noisy equations
        np.testing.assert_allclose(Dg[b].reshape(-1).numpy()[m], z[m], rtol=2e-2)
    # and on exact flow they agree to 1e-6
    flow, _ = g.rigid_flow(D, K, T)
    Dg, valid = g.triangulate_depth(flow, K, T)
    for b in range(B):
        P2 = K[b].numpy() @ T[b, :3, :].numpy()
        X = cv2.triangulatePoints(K[b].numpy() @ np.eye(3, 4), P2, grid[b].reshape(2, -1).numpy(),
                                  (grid[b] + flow[b]).reshape(2, -1).numpy())
        m = valid[b].reshape(-1).numpy()
        np.testing.assert_allclose(Dg[b].reshape(-1).numpy()[m], (X[2] / X[3])[m], rtol=1e-6)


def test_divergence_and_gradient_stencil():
    H, W = 6, 7
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    flow = torch.stack([3 * u + v ** 2, 2 * v - u], 0)[None]
    div = g.flow_divergence(flow)
    # unnormalised central differences: d/du (3u) -> 6, d/dv (2v) -> 4
    assert torch.allclose(div[0, 0, 1:-1, 1:-1], torch.full((H - 2, W - 2), 10.0, dtype=torch.float64))
    assert (div[0, 0, 0] == 0).all() and (div[0, 0, :, -1] == 0).all()
    D = (u ** 2 + 5 * v)[None, None]
    grad = g.depth_gradient(D)
    torch.testing.assert_close(grad[0, 0, 1:-1, 1:-1], 4 * u[1:-1, 1:-1])
    torch.testing.assert_close(grad[0, 1, 1:-1, 1:-1], torch.full((H - 2, W - 2), 10.0, dtype=torch.float64))


def test_dpc_terms_analytic_depth_pure_translation():
    """Slanted plane plus a smooth bump, pure translation with t3 != 0 (R = I so F^Rot = 0).

    C^F and C^D are equal in the continuum; the discrete stencil of eq. (8) makes both
    second-order accurate, so they differ by O(h^2 * third derivatives). We compare on interior
    pixels with a relative tolerance of 2% of the C^D range (the bump's curvature is ~1e-3 per
    px^2, so the O(h^2) truncation error is well below that), and check that the agreement
    becomes tighter when the field is sampled twice as finely (second-order convergence).
    """
    def run(H, W):
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
        su, sv = u / W, v / H
        D = 10 + 8 * su + 4 * sv + 3 * torch.exp(-((su - 0.4) ** 2 + (sv - 0.6) ** 2) / 0.02)
        D = D[None, None]
        K = torch.tensor([[[0.58 * W, 0, W / 2 - 0.7], [0, 1.92 * H, H / 2 + 0.4], [0, 0, 1]]], dtype=torch.float64)
        T = torch.eye(4, dtype=torch.float64)[None].clone()
        T[0, :3, 3] = torch.tensor([0.05, -0.02, -0.8], dtype=torch.float64)
        flow, _ = g.rigid_flow(D, K, T)
        cf, cd, valid = g.dpc_terms(D, flow, K, T[:, :3, 3])
        inner = valid.clone()
        inner[..., :3, :] = False
        inner[..., -3:, :] = False
        inner[..., :, :3] = False
        inner[..., :, -3:] = False
        err = (cf - cd).abs()[inner]
        return err.max() / cd[inner].abs().max(), cd[inner].abs().max()

    e1, scale = run(96, 128)
    e2, _ = run(192, 256)
    assert scale > 0.1  # the test is not vacuous: the depth gradient term is significant
    assert e1 < 0.02, e1
    assert e2 < e1 / 2.5, (e1, e2)  # ~4x for a second-order scheme


def test_dpc_sign_convention_against_wrong_sign():
    """Swapping the sign of t (the paper's own convention) must break the identity."""
    H, W = 64, 96
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    D = (10 + 6 * u / W + 3 * v / H)[None, None]
    K = torch.tensor([[[60.0, 0, 47.3], [0, 120.0, 31.8], [0, 0, 1]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, :3, 3] = torch.tensor([0.1, 0.0, -1.0], dtype=torch.float64)
    flow, _ = g.rigid_flow(D, K, T)
    cf, cd, valid = g.dpc_terms(D, flow, K, T[:, :3, 3])
    cf2, cd2, valid2 = g.dpc_terms(D, flow, K, -T[:, :3, 3])
    m = valid & valid2
    good = (cf - cd).abs()[m].mean()
    bad = (cf2 - cd2).abs()[m].mean()
    assert good < 1e-2 * bad


def _finite_grads(*tensors):
    for t in tensors:
        if t.grad is not None:
            assert torch.isfinite(t.grad).all()


@pytest.mark.parametrize("case", ["t_zero", "flow_zero", "behind", "outside"])
def test_degenerate_cases_finite_and_masked(case, gen):
    B, H, W = 2, 16, 24
    K = _K(B, H, W, gen).float().requires_grad_(False)
    D = (1 + 20 * torch.rand(B, 1, H, W, generator=gen)).float()
    T = _forward_pose(B, gen).float()
    flow = torch.randn(B, 2, H, W, generator=gen)
    if case == "t_zero":
        T[:, :3, 3] = 0
    if case == "flow_zero":
        T = torch.eye(4).expand(B, 4, 4).clone()
        flow = torch.zeros(B, 2, H, W)
    if case == "behind":
        D = -D
    if case == "outside":
        flow = flow * 1e4
    D = D.requires_grad_()
    T = T.requires_grad_()
    flow = flow.requires_grad_()
    rf, rv = g.rigid_flow(D, K, T)
    warped, inb = g.warp(torch.rand(B, 3, H, W, generator=gen), rf)
    Dg, tv = g.triangulate_depth(flow, K, T)
    rot, _ = g.rotational_flow(K, T[:, :3, :3], H, W)
    cf, cd, dv = g.dpc_terms(D, flow - rot, K, T[:, :3, 3])
    loss = (rf.sum() + warped.sum() + Dg.sum() + cf.sum() + cd.sum())
    assert torch.isfinite(loss)
    loss.backward()
    _finite_grads(D, T, flow)
    for out in (rf, warped, Dg, cf, cd):
        assert torch.isfinite(out).all()
    if case == "t_zero":
        assert not tv.any() and not dv.any()  # no parallax: depth undefined
    if case == "flow_zero":
        assert not tv.any() and not dv.any()
    if case == "behind":
        assert not rv.any() and not dv.any()
    if case == "outside":
        wv, inb2 = g.warp(torch.rand(B, 3, H, W), flow.detach())
        assert not inb2.any()


def test_scale_and_flip_intrinsics():
    K = torch.tensor([[100.0, 0, 63.5], [0, 90.0, 31.5], [0, 0, 1]])
    Ks = g.scale_intrinsics(K, 0.5, 0.5)
    # the image centre stays the image centre: (W-1)/2 -> (W/2-1)/2
    assert Ks[0, 2] == pytest.approx(31.5) and Ks[1, 2] == pytest.approx(15.5)
    assert Ks[0, 0] == pytest.approx(50.0) and Ks[1, 1] == pytest.approx(45.0)
    Kf = g.flip_intrinsics(torch.tensor([[100.0, 0, 60.0], [0, 90.0, 31.5], [0, 0, 1]]), 128)
    assert Kf[0, 2] == pytest.approx(67.0)


def test_flip_consistency_rigid_flow(gen):
    """Flipping depth and K (cx -> W-1-cx) and mirroring the motion (x -> -x) mirrors the flow."""
    B, H, W = 2, 10, 15
    K = _K(B, H, W, gen)
    D = 1 + 10 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    T = _forward_pose(B, gen)
    flow, _ = g.rigid_flow(D, K, T)
    S = torch.diag(torch.tensor([-1.0, 1, 1, 1], dtype=torch.float64))
    Tf = S @ T @ S
    flow_f, valid_f = g.rigid_flow(D.flip(-1), g.flip_intrinsics(K, W), Tf)
    expected = flow.flip(-1) * torch.tensor([-1.0, 1.0], dtype=torch.float64)[None, :, None, None]
    m = valid_f.expand_as(flow_f)
    assert m.float().mean() > 0.9
    torch.testing.assert_close(flow_f[m], expected[m], atol=1e-9, rtol=0)


def test_derotate_flow_gives_pure_translation_flow(gen):
    B, H, W = 2, 20, 30
    K = _K(B, H, W, gen)
    D = 3 + 30 * torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64)
    T = _forward_pose(B, gen)
    flow, _ = g.rigid_flow(D, K, T)
    ftra, valid = g.derotate_flow(flow, K, T[:, :3, :3])
    R = T[:, :3, :3]
    Tt = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    Tt[:, :3, 3:] = R.transpose(1, 2) @ T[:, :3, 3:]
    expected, _ = g.rigid_flow(D, K, Tt)
    assert valid.all()
    torch.testing.assert_close(ftra, expected, atol=1e-8, rtol=0)
