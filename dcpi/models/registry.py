"""Name -> constructor registries for depth and flow networks.

``create_depth_net("lite-mono-small", pretrained=False)`` is the same as
``LiteMono(variant="lite-mono-small", pretrained=False)``; the classes themselves can be used as
a ``class_path`` in LightningCLI YAML.  An unknown name raises a ValueError listing the valid
ones.
"""
from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from torch import nn

from .common import DepthNet
from .diffnet import DIFFNet
from .flow import DISFlowNet, FlowNet, RAFTFlowNet
from .litemono import LiteMono
from .resnet import ResNet18DepthNet, ResNet50DepthNet

__all__ = ["DEPTH_NETS", "FLOW_NETS", "create_depth_net", "list_depth_nets", "create_flow_net", "list_flow_nets"]

DEPTH_NETS: dict[str, Callable[..., DepthNet]] = {
    "resnet18": ResNet18DepthNet,
    "resnet50": ResNet50DepthNet,
    "diffnet": DIFFNet,
    "lite-mono": partial(LiteMono, variant="lite-mono"),
    "lite-mono-small": partial(LiteMono, variant="lite-mono-small"),
    "lite-mono-tiny": partial(LiteMono, variant="lite-mono-tiny"),
    "lite-mono-8m": partial(LiteMono, variant="lite-mono-8m"),
}

FLOW_NETS: dict[str, Callable[..., FlowNet]] = {
    "raft_large": partial(RAFTFlowNet, variant="raft_large"),
    "raft_small": partial(RAFTFlowNet, variant="raft_small"),
    "opencv_dis": DISFlowNet,
}


def _create(registry: dict[str, Callable[..., Any]], kind: str, name: str, kwargs: dict[str, Any]) -> nn.Module:
    if name not in registry:
        raise ValueError(f"unknown {kind} {name!r}; valid names: {', '.join(registry)}")
    return registry[name](**kwargs)


def create_depth_net(name: str, **kwargs: Any) -> DepthNet:
    """Build the depth network ``name`` (see :func:`list_depth_nets`) with constructor kwargs."""
    return _create(DEPTH_NETS, "depth network", name, kwargs)


def list_depth_nets() -> list[str]:
    return list(DEPTH_NETS)


def create_flow_net(name: str, **kwargs: Any) -> FlowNet:
    """Build the flow network ``name`` (see :func:`list_flow_nets`) with constructor kwargs."""
    return _create(FLOW_NETS, "flow network", name, kwargs)


def list_flow_nets() -> list[str]:
    return list(FLOW_NETS)
