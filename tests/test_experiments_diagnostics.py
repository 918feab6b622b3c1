"""dcpi.experiments.diagnostics: scores against analytic values and the synthetic set's exact GT."""
import math

import pytest
import torch

from dcpi.experiments.diagnostics import ScheduleLog, diagnose, diagnosis_table, masked_abs_rel, pose_errors, schedule_table
from dcpi.geometry import pose_vec2mat


def test_masked_abs_rel_against_analytic_values():
    """A depth twice the GT is Abs Rel 1 metric and 0 median-scaled (mean and median); an empty
    mask gives NaN."""
    gt = 5.0 + torch.rand(2, 1, 6, 7)
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[1] = False
    metric = masked_abs_rel(2 * gt, gt, mask, median_scale=False)
    scaled = masked_abs_rel(2 * gt, gt, mask, median_scale=True)
    assert metric[0] == pytest.approx(1.0, abs=1e-6) and scaled[0] == pytest.approx(0.0, abs=1e-6)
    assert masked_abs_rel(2 * gt, gt, mask, median_scale=False, stat="median")[0] == pytest.approx(1.0, abs=1e-6)
    assert math.isnan(metric[1]) and math.isnan(scaled[1])
    with pytest.raises(ValueError, match="stat"):
        masked_abs_rel(gt, gt, mask, median_scale=False, stat="max")


def test_pose_errors_against_analytic_values():
    """A pose rotated by 3 deg about y and translated sideways against a forward GT motion is 3 deg
    / 90 deg off, with its translation-norm ratio."""
    T_gt = pose_vec2mat(torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]))
    T = pose_vec2mat(torch.tensor([[0.0, float(torch.deg2rad(torch.tensor(3.0))), 0.0, 0.5, 0.0, 0.0]]))
    err = pose_errors(T, T_gt)
    assert err["rot_err_deg"][0] == pytest.approx(3.0, abs=1e-3)
    assert err["t_dir_err_deg"][0] == pytest.approx(90.0, abs=1e-3)
    assert err["rot_gt_deg"][0] == pytest.approx(0.0, abs=1e-2) and err["t_norm_ratio"][0] == pytest.approx(0.5)


@pytest.fixture(scope="module")
def val_loader(tiny_synthetic):
    from dcpi.data import SyntheticDataModule

    dm = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0)
    dm.setup("fit")
    return dm.val_dataloader()


def test_diagnose_control_reproduces_the_gt_depth(val_loader):
    """D^G from the GT flow and the GT pose (eq. 6) is the GT depth wherever the camera moves (the
    set's flow, pose and K conventions agree with eqs. 3-6), with both triangulation methods; the
    DIS prior is worse. The tiny set's validation camera barely moves in some pairs (4 mm), where
    triangulation is ill-posed: those images are left out."""
    diag = diagnose(val_loader, methods=("lsq", "paper"))
    per = diag["per_image"]
    moving = [i for i, t in enumerate(per["gt_pose_t_norm"]) if t > 0.01]
    assert moving and diag["n_images"] == len(per["gt_pose_t_norm"])
    for tag in ("dg_gt_flow_gt_pose", "dg_gt_flow_gt_pose_paper"):
        assert max(per[f"{tag}_abs_rel_metric_median"][i] for i in moving) < 1e-3, per
        assert min(per[f"{tag}_valid_static"][i] for i in moving) > 0.2, per
    assert min(per["dg_dis_gt_pose_abs_rel_metric_median"][i] for i in moving) > 1e-3
    assert diag["dis_epe_static_px"] > 0 and "posenet_t_dir_err_deg" not in diag
    table = diagnosis_table(diag)
    assert "| GT flow + GT pose |" in table and "PoseNet" not in table


def test_diagnose_with_a_model_scores_its_pose_and_depth(val_loader):
    from dcpi.losses import LossConfig
    from dcpi.models import PoseNet, create_depth_net
    from dcpi.module import DCPIDepth

    torch.manual_seed(0)
    model = DCPIDepth(create_depth_net("resnet18", pretrained=False), PoseNet(pretrained=False),
                      loss=LossConfig(cgdc=False, dpc=False, bsca=False))
    diag = diagnose(val_loader, model, max_batches=1)
    assert model.training  # put back as it was
    assert diag["n_images"] == 2 and diag["depthnet_abs_rel"] > 0 and diag["posenet_rot_err_deg"] >= 0
    assert "| GT flow + PoseNet pose |" in diagnosis_table(diag)
    with pytest.raises(ValueError, match="no batch"):
        diagnose([], model)


def test_schedule_table():
    epochs = [{"epoch": 0, "cpg_on": False, "dpc_on": False, "photometric": 0.2},
              {"epoch": 1, "cpg_on": True, "dpc_on": True, "photometric": 0.1, "cgdc": 0.05}]
    assert schedule_table(epochs).splitlines() == ["| epoch | CPG | DPC | photometric | cgdc |", "|---|---|---|---|---|",
                                                   "| 0 | off | off | 0.2000 | - |", "| 1 | on | on | 0.1000 | 0.0500 |"]
    assert ScheduleLog().epochs == []
