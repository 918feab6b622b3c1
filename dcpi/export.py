"""ONNX export of a DepthNet: the scale-0 disparity only."""
from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn


class Scale0Disparity(nn.Module):
    """Wraps a DepthNet so that it returns only the (B,1,H,W) scale-0 sigmoid disparity."""

    def __init__(self, depth_net: nn.Module) -> None:
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image: Tensor) -> Tensor:
        return self.depth_net(image)[0]


def export_onnx(depth_net: nn.Module, path: str | Path, height: int, width: int, batch_size: int = 1,
                dynamic_batch: bool = False, opset: int = 17) -> Path:
    """Write ``depth_net``'s scale-0 disparity to ONNX (input ``image`` (B,3,H,W) in [0,1],
    output ``disparity`` (B,1,H,W)). ``dynamic_batch`` makes B symbolic."""
    if height % 32 or width % 32:
        raise ValueError(f"export size must be divisible by 32, got height={height}, width={width}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = Scale0Disparity(depth_net).eval()
    dummy = torch.rand(batch_size, 3, height, width)
    kwargs = {}
    if dynamic_batch:
        kwargs["dynamic_axes"] = {"image": {0: "batch"}, "disparity": {0: "batch"}}
    with torch.no_grad():
        torch.onnx.export(model, (dummy,), str(path), input_names=["image"], output_names=["disparity"],
                          opset_version=opset, dynamo=False, **kwargs)
    return path
