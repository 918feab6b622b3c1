"""Losses against the synthetic set's exact GT (GT depth, pose and flow substituted)."""
import pytest

from dcpi import geometry as geo
from dcpi.losses import LossConfig, bsca_loss, cgdc_loss, dcpi_objective, photometric_error


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    from dcpi.data import SyntheticDataModule, synthetic

    root = tmp_path_factory.mktemp("synl") / "set"
    synthetic.generate(root, scenes=1, val_scenes=1, test_scenes=1, frames=6, height=64, width=192, seed=5,
                       ext="png", progress=False)
    dm = SyntheticDataModule(str(root), batch_size=3, num_workers=0, frame_ids=[0, 1], flip_p=0.0, jitter_p=0.0)
    dm.setup("fit")
    return next(iter(dm.val_dataloader()))


def depth_to_disp(depth, min_depth=0.1, max_depth=100.0):
    lo, hi = 1 / max_depth, 1 / min_depth
    return ((1 / depth) - lo) / (hi - lo)


def test_gt_substitution_on_synthetic_set(batch):
    frames, K, D = batch["frames"], batch["K"], batch["depth_gt"]
    T, flow = batch["pose_gt"], batch["flow_gt"]
    static = (~batch["dynamic_mask"].bool()) & (D < 100)  # sky is stored at 150 m
    # photometric error of frame t+1 warped with GT depth and pose, on static pixels
    rflow, rvalid = geo.rigid_flow(D, K, T)
    warped, inb = geo.warp(frames[:, 1], rflow)
    err = photometric_error(warped, frames[:, 0])
    m = static & inb & rvalid
    floor = err[m].mean()
    wrong, _ = geo.rigid_flow(D * 0.7, K, T)
    err_wrong = photometric_error(geo.warp(frames[:, 1], wrong)[0], frames[:, 0])[m].mean()
    assert floor < 0.05 and err_wrong > 1.5 * floor, (floor, err_wrong)
    # CGDC and BSCA vanish on static pixels with GT flow, GT pose and GT depth
    dg, tv = geo.triangulate_depth(flow, K, T)
    c = cgdc_loss(dg, D, tv & static)
    b = bsca_loss(rflow, flow, rvalid & static)
    assert c.mask.float().mean() > 0.5 and c.loss < 1e-3, c.loss
    assert b.mask.float().mean() > 0.5 and b.loss < 1e-3, b.loss
    # through the objective, on the whole image including the sky (max_depth raised to hold its
    # 150 m) and the moving vehicles, whose object motion the outlier masks mostly remove
    cfg = LossConfig(automask=False, max_depth=200.0)
    out = dcpi_objective(frames, [0, 1], {0: depth_to_disp(D, max_depth=200.0)}, {1: T}, K, cfg, flow=flow)
    assert out["terms"]["cgdc"] < 0.05 and out["terms"]["bsca"] < 0.05, out["terms"]
