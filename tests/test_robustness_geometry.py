"""Robustness of dcpi.geometry (issue 10): non-finite flows, and every function float32 under autocast
(bf16 on the CPU) with the values of a float32 run and the sub-pixel precision the CPG stream needs."""
from __future__ import annotations

import pytest
import torch

from dcpi import geometry as geo
from tests.conftest import bf16_autocast

BF16 = torch.bfloat16


def test_warp_with_non_finite_flow_stays_finite():
    """warp keeps its sampling grid finite even for NaN / inf flows (placeholders, masked out)."""
    img = torch.rand(1, 3, 8, 12)
    flow = torch.zeros(1, 2, 8, 12)
    flow[0, 0, 0, :4] = torch.tensor([float("nan"), float("inf"), -float("inf"), 1e38])
    out, inb = geo.warp(img, flow)
    assert torch.isfinite(out).all()
    assert not inb[0, 0, 0, :4].any() and inb[0, 0, 1:].all()


def _bf(x: torch.Tensor) -> torch.Tensor:
    """x rounded to bf16 and back: the float32 reference of a bf16 input."""
    return x.to(BF16).float()


def _geometry_outputs(D, K, T, flow, img, vec):
    R, t = T[:, :3, :3], T[:, :3, 3]
    out = {}
    out["pose_vec2mat"] = geo.pose_vec2mat(vec)
    out["invert_pose"] = geo.invert_pose(T)
    X = geo.backproject(D, K)
    out["backproject"] = X
    out["transform_points"] = geo.transform_points(X, T)
    out["project"] = geo.project(geo.transform_points(X, T), K)[0]
    out["rigid_flow"] = geo.rigid_flow(D, K, T)[0]
    out["rotational_flow"] = geo.rotational_flow(K, R, D.shape[-2], D.shape[-1])[0]
    out["derotate_flow"] = geo.derotate_flow(flow, K, R)[0]
    out["warp"] = geo.warp(img, flow)[0]
    out["triangulate_depth(lsq)"] = geo.triangulate_depth(flow, K, T, method="lsq")[0]
    out["triangulate_depth(paper)"] = geo.triangulate_depth(flow, K, T, method="paper")[0]
    out["flow_divergence"] = geo.flow_divergence(flow)
    out["depth_gradient"] = geo.depth_gradient(D)
    frot = geo.rotational_flow(K, R, *D.shape[-2:])[0]
    out["dpc_terms C_F"], out["dpc_terms C_D"], _ = geo.dpc_terms(D, flow - frot, K, t)
    return out


@pytest.mark.parametrize("input_dtype", [torch.float32, BF16], ids=["float32", "bfloat16"])
def test_geometry_is_float32_under_autocast(autocast_scene, input_dtype):
    """Under autocast every geometry function returns float32 and equals the float32 result (for
    bf16 inputs: the float32 result on the same bf16-rounded values)."""
    D, K, T = autocast_scene["depth"], autocast_scene["K"], autocast_scene["poses"][1]
    img = autocast_scene["frames"][:, 2]
    flow, _ = geo.rigid_flow(D, K, T)
    vec = torch.tensor([[0.01, 0.02, -0.01, 0.05, 0.02, -0.4], [0.3, -0.2, 0.1, 1.0, -2.0, 3.0]])
    args = (D, K, T, flow, img, vec)
    if input_dtype == BF16:
        args = tuple(_bf(a) for a in args)
    ref = _geometry_outputs(*args)
    with bf16_autocast():
        out = _geometry_outputs(*(a.to(input_dtype) for a in args))
    bad = {}
    for k, v in out.items():
        if v.dtype != torch.float32:
            bad[k] = f"dtype {v.dtype}"
            continue
        err = (v - ref[k]).abs().max().item()
        tol = 1e-4 * max(1.0, ref[k].abs().max().item())
        if not err <= tol:
            bad[k] = f"max |diff| {err:.3g} > {tol:.3g}"
    assert not bad, f"geometry under autocast(bf16) with {input_dtype} inputs: {bad}"


def test_autocast_rigid_flow_and_triangulation_precision(autocast_scene):
    """The sub-pixel precision the CPG stream depends on survives autocast: rigid_flow matches
    float32 within 1e-3 px and triangulating the exact rigid flow recovers the depth to float32
    precision."""
    D, K, T = autocast_scene["depth"], autocast_scene["K"], autocast_scene["poses"][1]
    ref, _ = geo.rigid_flow(D, K, T)
    with bf16_autocast():
        fl, v = geo.rigid_flow(D, K, T)
        dg, tv = geo.triangulate_depth(ref, K, T)
        dgp, tvp = geo.triangulate_depth(ref, K, T, method="paper")
    assert fl.dtype == torch.float32 and dg.dtype == torch.float32
    assert (fl - ref).abs().max() < 1e-3
    assert tv.float().mean() > 0.9 and tvp.float().mean() > 0.5
    rel = ((dg - D).abs() / D)[tv]
    assert rel.max() < 1e-3, rel.max()
    relp = ((dgp - D).abs() / D)[tvp]
    assert relp.median() < 1e-3, relp.median()
