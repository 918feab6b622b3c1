"""Pieces shared by the depth networks.

* :func:`disp_to_depth` -- Monodepth2's conversion of the sigmoid output into depth
  (Godard et al., "Digging into self-supervised monocular depth estimation", ICCV 2019, sec. 4):
  ``scaled_disp = 1/max_depth + (1/min_depth - 1/max_depth) * disp``, ``depth = 1/scaled_disp``.
* :class:`DepthNet` -- the base class.  ``forward(x)`` takes images (B,3,H,W) in [0,1] (any
  normalisation is done inside each network) and returns ``{s: disp_s}`` for
  ``s = 0 .. num_scales-1``, ``disp_s`` a sigmoid output (B,1,H/2^s,W/2^s).  H and W must be
  multiples of 32 (checked, ValueError naming the value).
* :class:`Conv3x3` / :class:`ConvBlock` -- Monodepth2's decoder layer: reflection padding, 3x3 conv
  (with bias), ELU.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from .weights import LoadReport, load_checkpoint

__all__ = ["disp_to_depth", "DepthNet", "Conv3x3", "ConvBlock", "check_input_size", "count_parameters"]


def disp_to_depth(disp: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> tuple[Tensor, Tensor]:
    """Sigmoid disparity -> ``(scaled_disp, depth)`` with depth in [min_depth, max_depth]."""
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


def check_input_size(x: Tensor, multiple: int = 32, name: str = "DepthNet") -> None:
    """Raise ValueError unless ``x`` is (B,3,H,W) with H and W multiples of ``multiple``."""
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(f"{name} expects images of shape (B,3,H,W), got {tuple(x.shape)}")
    h, w = int(x.shape[-2]), int(x.shape[-1])
    for label, v in (("height", h), ("width", w)):
        if v % multiple != 0:
            raise ValueError(
                f"{name}: input {label} {v} is not divisible by {multiple} (input size {h}x{w}); "
                f"resize or crop the images to a multiple of {multiple}"
            )


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution (with bias)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(int(in_channels), int(out_channels), 3)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 followed by ELU (Monodepth2's decoder block)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.nonlin(self.conv(x))


class DepthNet(nn.Module):
    """Base class: an encoder (attribute ``encoder``) and a decoder (attribute ``decoder``).

    Subclasses implement ``_forward(x)`` on size-checked [0,1] images, and set ``num_scales``.
    ``load_report`` holds the :class:`LoadReport` of the last ``weights_path`` / pretrained load
    (None when the network is randomly initialised).
    """

    num_scales: int = 4
    input_multiple: int = 32

    def __init__(self) -> None:
        super().__init__()
        self.load_report: Optional[LoadReport] = None

    def forward(self, x: Tensor) -> dict[int, Tensor]:
        check_input_size(x, self.input_multiple, type(self).__name__)
        return self._forward(x)

    def _forward(self, x: Tensor) -> dict[int, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def load_weights(self, path: str) -> LoadReport:
        """Load a local checkpoint (whole net, encoder only, or bare backbone); see ``weights``."""
        self.load_report = load_checkpoint(self, path, prefixes=("", "encoder."))
        return self.load_report

    @torch.no_grad()
    def predict_depth(self, x: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> Tensor:
        """Convenience: full-resolution depth (B,1,H,W) via :func:`disp_to_depth`."""
        return disp_to_depth(self(x)[0], min_depth, max_depth)[1]
