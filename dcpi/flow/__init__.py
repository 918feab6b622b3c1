"""Supervised flow training: the job that makes a trained correspondence prior (issue #36).

* :class:`FlowTraining` (``dcpi.flow.module``): a LightningModule that trains a flow network on GT
  flow (RAFT's sequence loss, AdamW + one-cycle) and measures EPE / Fl on all, static and dynamic
  pixels; ``save_flow_weights`` / :func:`export_flow_weights` write the file the flow net's
  ``weights_path`` loads strictly.
* :class:`RAFTLevelsFlowNet` (``dcpi.flow.nets``): torchvision RAFT with a configurable correlation
  pyramid, a ``dcpi.models.FlowNet`` that runs at the synthetic set's 64 px height.
* DataModules (``dcpi.flow.data``): :class:`SyntheticFlowDataModule` (a set generated for flow, kept
  apart from the depth set), :class:`KittiFlowDataModule`, :class:`SintelFlowDataModule`,
  :class:`ChairsFlowDataModule`; exact augmentation (``dcpi.flow.augment``); the file formats
  (``dcpi.flow.formats``: KITTI 16-bit png, ``.flo``); losses and metrics (``dcpi.flow.metrics``).

* :class:`FlowCurve` (``dcpi.flow.curve``): the learning curve of a run, CSV + PNG.

``docs/flow.md`` describes the job. The flow convention is the project's: ``F_{t->s}`` in pixels,
``p_s = p_t + F(p_t)``, channel 0 = u (column).
"""
from .augment import FlowAugmentation
from .curve import FlowCurve
from .data import (
    ChairsFlowDataModule,
    FlowDataModule,
    FlowPairDataset,
    KittiFlowDataModule,
    SintelFlowDataModule,
    SyntheticFlowDataModule,
)
from .formats import read_flo, read_flow, read_kitti_flow, write_flo, write_kitti_flow
from .metrics import FlowLossConfig, FlowMetrics, flow_metrics, sequence_loss
from .module import FlowOptimConfig, FlowTraining, export_flow_weights
from .nets import RAFTLevelsFlowNet, flow_predictions, weights_module

__all__ = [
    "FlowTraining", "FlowOptimConfig", "FlowLossConfig", "export_flow_weights", "RAFTLevelsFlowNet",
    "flow_predictions", "weights_module", "FlowAugmentation", "FlowDataModule", "FlowPairDataset",
    "SyntheticFlowDataModule", "KittiFlowDataModule", "SintelFlowDataModule", "ChairsFlowDataModule",
    "read_flo", "write_flo", "read_kitti_flow", "write_kitti_flow", "read_flow", "FlowMetrics", "flow_metrics",
    "sequence_loss", "FlowCurve",
]
