"""The fused CPU kernels (dcpi/losses/csrc/photometric.cpp, issue #17) against the torch code they
accelerate, at stated tolerances on values and gradients (not bits): the per-pair photometric error
against the reference of eq. (2) (``dcpi.losses.photometric.photometric_error`` with the kernel
``torch``), the rigid warp's grid against ``geometry.rigid_flow`` + ``geometry.warp``, and every
loss value and gradient of the objective; plus the setting that chooses the kernel and its fallback.

Tolerances: the kernel computes the same float32 operations as the reference, but the gradient's
sums are ordered differently. Errors lie in [0, 1]: ``ATOL`` absolute; gradients: ``GRAD_TOL`` of
the tensor's max |g|. Measured on an AVX2 EPYC: values within 1e-6 relative; the objective's input
gradients within 1.1e-5 of their max |g| (the per-pair ones closer).
"""
from __future__ import annotations

import os
import shutil
import warnings

import pytest
import torch

from dcpi import settings
from dcpi.losses import _fused_cpu as fz
from dcpi.losses import photometric as ph

pytestmark = pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                                reason="no C++ compiler: the fused kernel cannot be built here")

ATOL = 1e-6
GRAD_TOL = 3e-5


def assert_close_to(got: torch.Tensor, want: torch.Tensor, what: str, tol: float = GRAD_TOL) -> None:
    """``got`` within ``tol`` of ``want``'s max |entry| (NaN where ``want`` has NaN)."""
    assert torch.equal(got.isnan(), want.isnan()), what
    scale = float(want.nan_to_num().abs().max())
    err = float((got - want).nan_to_num().abs().max())
    assert err <= tol * scale + 1e-12, f"{what}: max deviation {err:.3e}, {err / max(scale, 1e-30):.2e} of max |{what}|"


def _pair(seed: int, B: int, H: int, W: int):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(B, 3, H, W, generator=g)
    x = 0.7 * torch.rand(B, 3, H, W, generator=g) + 0.3 * y
    if H >= 6 and W >= 7:
        x[0, :, :5, :6] = y[0, :, :5, :6]  # SSIM exactly 1: the clamp at its bound, no gradient
    if B > 1 and H >= 12 and W >= 20:
        x[1, :, 8:12, 10:20] = 0.5  # constant patch
    gout = torch.rand(B, 1, H, W, generator=g) * 1e-4
    return x, y, gout


def _error_and_grad(x0, y, gout, stats=None):
    x = x0.clone().requires_grad_(True)
    out = ph.photometric_error(x, y, 0.85, stats)
    out.backward(gout)
    return out.detach(), x.grad


@pytest.mark.parametrize("seed,B,H,W", [(0, 2, 20, 36), (1, 1, 7, 9), (2, 3, 2, 2), (3, 2, 33, 65)])
def test_fused_kernel_matches_the_reference(seed, B, H, W):
    x0, y, gout = _pair(seed, B, H, W)
    with settings.overridden(photometric_kernel="torch"):
        assert not fz.applies(x0)
        ref_out, ref_grad = _error_and_grad(x0, y, gout)
        ref_fwd = ph.photometric_error(x0, y)
    with settings.overridden(photometric_kernel="cpp"):
        assert fz.applies(x0)
        out, grad = _error_and_grad(x0, y, gout)
        with torch.no_grad():  # the forward-only path (identity errors)
            fwd = ph.photometric_error(x0, y)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=ATOL)
    torch.testing.assert_close(fwd, ref_fwd, rtol=0, atol=ATOL)
    assert_close_to(grad, ref_grad, "gradient")
    if H >= 6 and W >= 7:  # x = y over every window that reaches these pixels: SSIM exactly 1, whose
        # clamp passes no gradient, and |x - y| = 0, whose sign is 0: none in either
        assert not ref_grad[0, :, :3, :4].any() and not grad[0, :, :3, :4].any()


def test_fused_kernel_takes_strided_views_and_shared_stats():
    """A frame of a (B,F,3,H,W) clip is a strided view; the target's statistics are shared."""
    g = torch.Generator().manual_seed(5)
    clip = torch.rand(2, 3, 3, 18, 30, generator=g)
    y, x0 = clip[:, 0], clip[:, 1]
    gout = torch.rand(2, 1, 18, 30, generator=g)
    results = []
    for k in ("torch", "cpp"):
        with settings.overridden(photometric_kernel=k):
            results.append(_error_and_grad(x0, y, gout, ph.target_stats(y)))
    torch.testing.assert_close(results[1][0], results[0][0], rtol=0, atol=ATOL)
    assert_close_to(results[1][1], results[0][1], "gradient")


def test_the_comparison_can_fail():
    """Guards the comparisons above: the kernel's output moves with its input, as eq. (2) says
    (zero error for x = y; for x = y + 0.1 at least the L1 part, 0.15 * 0.1), and a gradient off by
    twice the tolerance is caught."""
    with settings.overridden(photometric_kernel="cpp"):
        y = torch.rand(1, 3, 10, 12, generator=torch.Generator().manual_seed(0))
        assert float(ph.photometric_error(y, y).abs().max()) == 0.0
        e = ph.photometric_error(y + 0.1, y)
        assert float(e.min()) >= 0.15 * 0.1 - 1e-6
    g = torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(1))
    bad = g.clone()
    bad[1, 2, 3, 4] += 2 * GRAD_TOL * float(g.abs().max())
    with pytest.raises(AssertionError, match="max deviation"):
        assert_close_to(bad, g, "gradient")
    assert_close_to(g + 0.5 * GRAD_TOL * float(g.abs().max()), g, "gradient")


@pytest.mark.parametrize("case", ["pcg", "full", "full_variants"])
def test_objective_with_the_fused_kernel_matches_the_reference(case):
    """Every loss term, mask and input gradient of ``dcpi_objective`` on the loss-equality batch."""
    from dcpi.losses import LossConfig, dcpi_objective
    from tests.test_loss_equality import CASES, make_inputs

    inp = make_inputs()
    spec = CASES[case]
    cfg = LossConfig(**spec["cfg"])
    leaves = list(inp["disps"].values()) + list(inp["poses"].values()) + [inp["flow"]]
    results = []
    for k in ("torch", "cpp"):
        for leaf in leaves:
            leaf.grad = None
        with settings.overridden(photometric_kernel=k):
            out = dcpi_objective(inp["frames"], inp["frame_ids"], inp["disps"], inp["poses"], inp["K"], cfg,
                                 flow=inp["flow"], pseudo_depth=inp["pseudo_depth"] if spec.get("pseudo_depth") else None,
                                 **spec["kw"])
            out["loss"].backward()
        results.append((out, [leaf.grad.clone() for leaf in leaves if leaf.grad is not None]))
    (a, ga), (b, gb) = results
    assert a["terms"].keys() == b["terms"].keys()
    for name in a["terms"]:
        torch.testing.assert_close(b["terms"][name], a["terms"][name], rtol=1e-6, atol=0, msg=name)
    for name in a["masks"]:
        assert torch.equal(a["masks"][name], b["masks"][name]), name
    assert len(ga) == len(gb) == (6 if case == "pcg" else 7)
    for i, (x, y) in enumerate(zip(ga, gb, strict=True)):
        assert_close_to(y, x, f"gradient of input {i}")


def test_the_setting_chooses_the_kernel():
    with settings.overridden(photometric_kernel="cpp"):
        assert fz.applies(torch.zeros(1, 3, 4, 4))
        assert not fz.applies(torch.zeros(1, 3, 4, 4, dtype=torch.float64))
    with settings.overridden(photometric_kernel="torch"):
        assert not fz.applies(torch.zeros(1, 3, 4, 4))


def test_a_failed_build_falls_back_with_a_warning_or_raises_when_asked(monkeypatch):
    monkeypatch.setattr(fz, "_ext", False)
    monkeypatch.setattr(fz, "_error", "OSError: no compiler")
    monkeypatch.setattr(fz, "_warned", False)
    x, y, _ = _pair(0, 1, 8, 10)
    with settings.overridden(photometric_kernel="auto"):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            assert not fz.applies(x)
            out = ph.photometric_error(x, y)  # the torch formulation
        assert any("photometric.cpp" in str(m.message) and "no compiler" in str(m.message) for m in w)
        assert out.shape == (1, 1, 8, 10)
        with warnings.catch_warnings(record=True) as w:  # said once per process, not at every call
            warnings.simplefilter("always")
            assert not fz.applies(x)
        assert not w
    with settings.overridden(photometric_kernel="cpp"), pytest.raises(RuntimeError, match="photometric.cpp.*no compiler"):
        fz.applies(x)


def test_the_ninja_package_binary_is_put_on_path(monkeypatch):
    """A venv's python run by its full path (venv not activated) has no ninja on PATH; the loader
    adds the ninja package's BIN_DIR, once, before building."""
    ninja = pytest.importorskip("ninja")
    monkeypatch.setenv("PATH", "/usr/bin")
    fz._ninja_on_path()
    assert os.environ["PATH"].split(os.pathsep) == [ninja.BIN_DIR, "/usr/bin"]
    fz._ninja_on_path()
    assert os.environ["PATH"].split(os.pathsep) == [ninja.BIN_DIR, "/usr/bin"]


# --------------------------------------------------------------------------- the fused rigid warp
def _rigid_scene(seed: int, B: int, H: int, W: int):
    """Depths, poses and intrinsics whose warp has every case: points behind the source camera
    (z below min_depth), sample points far outside the image (the grid's clamp at +-2, no
    gradient), a NaN depth, and ordinary pixels."""
    from dcpi import geometry as geo

    g = torch.Generator().manual_seed(seed)
    K = torch.zeros(B, 3, 3)
    K[:, 0, 0], K[:, 1, 1] = 0.6 * W * (1 + 0.1 * torch.rand(B, generator=g)), 1.9 * H
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = (W - 1) / 2, (H - 1) / 2 + torch.rand(B, generator=g), 1.0
    vec = torch.cat([0.05 * torch.randn(B, 3, generator=g), 0.3 * torch.randn(B, 3, generator=g)], 1)
    vec[0, 5] = -2.5  # the source camera 2.5 m behind: near points are behind it
    T = geo.pose_vec2mat(vec)
    depth = 1.0 + 30.0 * torch.rand(B, 1, H, W, generator=g)
    depth[0, 0, 0, : max(1, W // 3)] = 0.2  # z < min_depth in the source camera
    if H * W >= 4:
        depth[-1, 0, -1, -1] = float("nan")
    src = torch.rand(B, 3, H, W, generator=g)
    gout = torch.rand(B, 3, H, W, generator=g) - 0.5
    return depth, T, K, src, gout


def _warp_and_grads(depth0, T0, K, src, gout, fused: bool, depth_grad: bool = True, pose_grad: bool = True):
    from dcpi import geometry as geo

    depth, T = depth0.clone().requires_grad_(depth_grad), T0.clone().requires_grad_(pose_grad)
    rays = geo.pixel_rays(K, *depth.shape[-2:])
    if fused:
        assert fz.rigid_grid_applies(rays, T, K)
        warped = geo.sample(src, fz.rigid_grid(depth, rays, T, K))
    else:
        warped = geo.warp(src, geo.rigid_flow(depth, K, T, rays=rays)[0], with_in_bounds=False)[0]
    warped.backward(gout)
    return warped.detach(), depth.grad, T.grad


@pytest.mark.parametrize("seed,B,H,W", [(0, 2, 20, 36), (1, 1, 7, 9), (2, 3, 2, 2), (3, 4, 33, 65)])
def test_rigid_grid_matches_the_geometry_warp(seed, B, H, W):
    """The fused warp gives ``geometry.rigid_flow`` + ``geometry.warp``'s warped image and its
    gradients with respect to depth and pose, NaN and clamped pixels included."""
    from dcpi import geometry as geo

    depth, T, K, src, gout = _rigid_scene(seed, B, H, W)
    with settings.overridden(photometric_kernel="cpp"):
        ref = _warp_and_grads(depth, T, K, src, gout, fused=False)
        got = _warp_and_grads(depth, T, K, src, gout, fused=True)
        with torch.no_grad():  # the forward-only path
            grid = fz.rigid_grid(depth, geo.pixel_rays(K, H, W), T, K)
    for name, a, b in zip(("warped", "depth grad", "pose grad"), got, ref, strict=True):
        assert_close_to(a, b, name)
    assert_close_to(geo.sample(src, grid), ref[0], "forward-only warped")
    assert ref[1].nan_to_num().abs().sum() > 0 and ref[2].nan_to_num().abs().sum() > 0  # the gradients exist
    if seed == 0:  # the scene has each case
        flow, valid = geo.rigid_flow(depth, K, T)
        pix = geo.pixel_grid(B, H, W) + flow
        outside = (pix[:, 0] < -W / 2) | (pix[:, 0] > 1.5 * W) | (pix[:, 1] < -H / 2) | (pix[:, 1] > 1.5 * H)
        assert (~valid).any() and outside.any() and depth.isnan().any()


def test_rigid_grid_with_the_pose_or_the_depth_fixed():
    """Only the inputs that need a gradient get one, and each is the geometry's."""
    depth, T, K, src, gout = _rigid_scene(5, 2, 12, 16)
    with settings.overridden(photometric_kernel="cpp"):
        for d_grad, t_grad in ((True, False), (False, True)):
            (_, d0, t0), (_, d1, t1) = (_warp_and_grads(depth, T, K, src, gout, fused, d_grad, t_grad)
                                        for fused in (False, True))
            assert (d1 is None) == (not d_grad) and (t1 is None) == (not t_grad)
            for name, a, b in (("depth grad", d0, d1), ("pose grad", t0, t1)):
                if a is not None:
                    assert_close_to(b, a, name)


def test_rigid_grid_applies_only_where_it_computes_the_same():
    import inspect

    from dcpi import geometry as geo

    md = {f: inspect.signature(f).parameters["min_depth"].default for f in (fz.rigid_grid, geo.rigid_flow)}
    assert len(set(md.values())) == 1, md  # the objective relies on the same default

    depth, T, K, _, _ = _rigid_scene(0, 2, 8, 10)
    rays = geo.pixel_rays(K, 8, 10)
    with settings.overridden(photometric_kernel="cpp"):
        assert fz.rigid_grid_applies(rays, T, K)
        assert not fz.rigid_grid_applies(rays.double(), T.double(), K.double())
        assert not fz.rigid_grid_applies(rays, T[:1], K)  # batch sizes differ
        assert not fz.rigid_grid_applies(rays, T, K.clone().requires_grad_(True))  # K's gradient: none here
    with settings.overridden(photometric_kernel="torch"):
        assert not fz.rigid_grid_applies(rays, T, K)
