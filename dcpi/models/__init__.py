"""Networks of DCPI-Depth (Zhang et al., "DCPI-Depth: explicitly infusing dense correspondence
prior to unsupervised monocular depth estimation", IEEE TIP 2025).

* Depth networks (``create_depth_net`` / ``list_depth_nets``): ``resnet18``, ``resnet50``
  (Monodepth2), ``diffnet`` (HRNet-18 + DIFFNet decoder), ``lite-mono``, ``lite-mono-small``,
  ``lite-mono-tiny``, ``lite-mono-8m``.  ``forward(x in [0,1]) -> {scale: sigmoid disparity}``;
  :func:`dcpi.geometry.disp_to_depth` turns disparity into depth.
* :class:`PoseNet` -- Monodepth2's two-frame ResNet-18 pose network; ``pose(target, source,
  frame_id)`` gives T_{t->s}.
* Flow networks (``create_flow_net`` / ``list_flow_nets``): ``raft_large``, ``raft_small``
  (torchvision RAFT), ``opencv_dis`` (DIS, with an optional trainable refiner).  ``forward(img_t,
  img_s) -> F_{t->s}`` in pixels.
* :mod:`dcpi.models.weights` -- ImageNet downloads, local checkpoints and released models
  (``weights_path=<folder>``: ``encoder.pth`` + ``depth.pth``, ``pose_encoder.pth`` + ``pose.pth``,
  princeton-vl RAFT files), with load reports and ``strict_load``.
"""
from .common import DepthNet, check_input_size, count_parameters
from .diffnet import DIFFNet
from .flow import DISFlowNet, FlowNet, RAFTFlowNet
from .litemono import LITE_MONO_VARIANTS, PUBLISHED_PARAMETERS, LiteMono
from .pose import PoseNet
from .registry import create_depth_net, create_flow_net, list_depth_nets, list_flow_nets
from .resnet import ResNet18DepthNet, ResNet50DepthNet, ResNetDepthNet
from .weights import LoadReport, StrictLoadError, load_checkpoint, load_weights

__all__ = [
    "DepthNet",
    "ResNetDepthNet",
    "ResNet18DepthNet",
    "ResNet50DepthNet",
    "DIFFNet",
    "LiteMono",
    "LITE_MONO_VARIANTS",
    "PUBLISHED_PARAMETERS",
    "PoseNet",
    "FlowNet",
    "RAFTFlowNet",
    "DISFlowNet",
    "check_input_size",
    "count_parameters",
    "create_depth_net",
    "list_depth_nets",
    "create_flow_net",
    "list_flow_nets",
    "LoadReport",
    "StrictLoadError",
    "load_checkpoint",
    "load_weights",
]
