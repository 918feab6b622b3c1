"""dcpi_objective under mixed precision (issue 10): every term float32 under autocast (bf16 on the
CPU), equal to the float32 run on the same inputs, also when the networks return bf16 disparities."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from dcpi import geometry as geo
from dcpi.losses import LossConfig, dcpi_objective
from tests.conftest import bf16_autocast, float32_term_mismatches

BF16 = torch.bfloat16


def _depth_to_disp(depth, min_depth=0.1, max_depth=100.0):
    lo, hi = 1 / max_depth, 1 / min_depth
    return ((1 / depth) - lo) / (hi - lo)


def _objective_inputs(scene):
    disp = _depth_to_disp(scene["depth"])
    disps = {s: F.interpolate(disp, scale_factor=1 / 2**s, mode="bilinear") if s else disp for s in range(4)}
    flow, _ = geo.rigid_flow(scene["depth"], scene["K"], scene["poses"][1])
    flow = flow + 0.05 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(0))
    pseudo = scene["depth"] * 3.0
    return disps, flow, pseudo


@pytest.mark.parametrize("derotation", ["subtract", "homography"])
def test_objective_identical_inputs_autocast_matches_float32(autocast_scene, derotation):
    """dcpi_objective on identical float32 inputs: every term is float32 and equals the float32
    run (tight), inside and outside autocast(bf16)."""
    disps, flow, pseudo = _objective_inputs(autocast_scene)
    cfg = LossConfig(normal_weight=0.1, dpc_outlier=None, derotation=derotation)
    kw = dict(flow=flow, cpg_on=True, dpc_on=True, pseudo_depth=pseudo)
    ref = dcpi_objective(autocast_scene["frames"], autocast_scene["frame_ids"], disps, autocast_scene["poses"],
                         autocast_scene["K"], cfg, **kw)
    with bf16_autocast():
        out = dcpi_objective(autocast_scene["frames"], autocast_scene["frame_ids"], disps, autocast_scene["poses"],
                             autocast_scene["K"], cfg, **kw)
    bad = float32_term_mismatches(ref, out, rel=1e-5, abs_=1e-7, digits=6)
    assert not bad, bad
    assert ref["terms"]["cgdc"] > 0 and ref["terms"]["bsca"] > 0 and ref["terms"]["dpc"] > 0
    assert out["maps"]["depth"].dtype == torch.float32


def test_objective_bf16_network_outputs_are_computed_in_float32(autocast_scene):
    """Under autocast the networks return bf16 disparities: the objective upcasts them, so each
    term is float32 and equals the float32 objective of the same (bf16-rounded) disparities."""
    disps, flow, pseudo = _objective_inputs(autocast_scene)
    disps_bf = {s: d.to(BF16) for s, d in disps.items()}
    disps_ref = {s: d.float() for s, d in disps_bf.items()}
    cfg = LossConfig(normal_weight=0.1, dpc_outlier=None)
    kw = dict(flow=flow, cpg_on=True, dpc_on=True, pseudo_depth=pseudo)
    ref = dcpi_objective(autocast_scene["frames"], autocast_scene["frame_ids"], disps_ref, autocast_scene["poses"],
                         autocast_scene["K"], cfg, **kw)
    with bf16_autocast():
        out = dcpi_objective(autocast_scene["frames"], autocast_scene["frame_ids"], disps_bf, autocast_scene["poses"],
                             autocast_scene["K"], cfg, **kw)
    for k, r in ref["terms"].items():
        v = out["terms"][k]
        assert v.dtype == torch.float32, (k, v.dtype)
        assert torch.isfinite(v), k
        assert abs(v.item() - r.item()) <= 1e-5 * abs(r.item()) + 1e-7, (k, v.item(), r.item())
