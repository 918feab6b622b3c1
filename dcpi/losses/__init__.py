"""Losses of DCPI-Depth as pure, batched functions (paper eqs. 2, 7, 15, 16)."""
from dcpi.losses.common import masked_mean, valid_fraction
from dcpi.losses.cpg import MaskedLoss, bsca_loss, cgdc_loss, dpc_loss
from dcpi.losses.normal import normal_loss
from dcpi.losses.objective import LossConfig, dcpi_objective
from dcpi.losses.photometric import edge_aware_smoothness, min_reprojection_loss, photometric_error, ssim_dissimilarity
from dcpi.losses.schedule import CPGSchedule, cpg_schedule, dpc_start_epoch

__all__ = [
    "masked_mean", "valid_fraction", "MaskedLoss", "bsca_loss", "cgdc_loss", "dpc_loss", "normal_loss",
    "LossConfig", "CPGSchedule", "cpg_schedule", "dcpi_objective", "dpc_start_epoch", "edge_aware_smoothness",
    "min_reprojection_loss", "photometric_error", "ssim_dissimilarity",
]
