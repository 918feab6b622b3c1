"""Monodepth2's ResNet depth network (Godard et al., ICCV 2019), used by DCPI-Depth's ResNet rows.

Encoder
    A torchvision ResNet (18/34/50/101/152) without its classifier (``fc`` replaced by an
    identity, the global pool unused).  Images in [0,1] are normalised inside as
    ``(x - 0.45) / 0.225`` (Monodepth2's constants).  Five features at H/2 (after the stem conv),
    H/4 (layer1, after the max-pool), H/8, H/16, H/32, with channels [64,64,128,256,512] for
    ResNet-18/34 and [64,256,512,1024,2048] for ResNet-50 and deeper.  Parameter names are
    torchvision's under ``encoder.`` -- so a torchvision ImageNet state dict and Monodepth2's
    ``encoder.pth`` load through ``weights_path`` as they are.
Decoder
    Monodepth2's: channels [16,32,64,128,256]; at each level i = 4..0 a ConvBlock (reflection
    pad, 3x3 conv, ELU), x2 upsampling, concatenation with the encoder skip of the same
    resolution (none at level 0), a second ConvBlock; a 3x3 conv + sigmoid head at levels 0..3.
    Disparity at scale s has resolution H/2^s.  The upsampling is bilinear (align_corners=False)
    by default, as in the official DCPI-Depth release's decoder (its reference outputs agree only
    so); Monodepth2's own decoder upsamples nearest: ``upsample_mode="nearest"`` for Monodepth2's
    released models.
Released models
    ``weights_path=<folder with encoder.pth + depth.pth>``: Monodepth2's ``ResnetEncoder`` keys
    (``encoder.<torchvision name>``) are ours; its ``DepthDecoder`` keys ``decoder.<i>`` follow the
    creation order upconv(4,0), upconv(4,1), ..., upconv(0,1), dispconv(0..3).  The encoder's
    ImageNet classifier ``encoder.fc.*``, which the release keeps but never uses, is ignored.
Size
    ResNet-18: 11,176,512 (encoder) + 3,152,724 (decoder) = 14,329,236 parameters, the
    Monodepth2 figure.
ImageNet weights
    ``pretrained=True`` loads ``ResNet{N}_Weights.IMAGENET1K_V1`` (the weights Monodepth2 used).
"""
from __future__ import annotations

from typing import Literal

import torch
import torchvision
from torch import Tensor, nn
from torch.nn import functional as F

from .common import Conv3x3, ConvBlock, DepthNet
from .weights import download_or_explain, load_state_dict_into

__all__ = ["ResNetDepthNet", "ResNet18DepthNet", "ResNet50DepthNet", "MonodepthDecoder", "build_resnet"]

_RESNETS = {
    18: ("resnet18", "ResNet18_Weights"),
    34: ("resnet34", "ResNet34_Weights"),
    50: ("resnet50", "ResNet50_Weights"),
    101: ("resnet101", "ResNet101_Weights"),
    152: ("resnet152", "ResNet152_Weights"),
}


def build_resnet(num_layers: int, pretrained: bool = False) -> tuple[nn.Module, list[int]]:
    """torchvision ResNet without classifier, optionally with ImageNet (IMAGENET1K_V1) weights.

    Returns the network and its five feature channel counts.
    """
    if num_layers not in _RESNETS:
        raise ValueError(f"num_layers must be one of {sorted(_RESNETS)}, got {num_layers}")
    fn_name, weights_name = _RESNETS[num_layers]
    net: nn.Module = getattr(torchvision.models, fn_name)(weights=None)
    if pretrained:
        enum = getattr(torchvision.models, weights_name).IMAGENET1K_V1
        sd = download_or_explain(lambda: enum.get_state_dict(progress=False), f"torchvision {fn_name} ({enum})")
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
        load_state_dict_into(net, sd, source=f"torchvision {weights_name}.IMAGENET1K_V1", prefixes=("",))
    net.fc = nn.Identity()
    channels = [64, 64, 128, 256, 512] if num_layers < 50 else [64, 256, 512, 1024, 2048]
    return net, channels


def resnet_features(net: nn.Module, x: Tensor) -> list[Tensor]:
    """The five Monodepth2 features of a torchvision ResNet (x already normalised)."""
    x = net.relu(net.bn1(net.conv1(x)))
    f0 = x
    f1 = net.layer1(net.maxpool(x))
    f2 = net.layer2(f1)
    f3 = net.layer3(f2)
    f4 = net.layer4(f3)
    return [f0, f1, f2, f3, f4]


class MonodepthDecoder(nn.Module):
    """Monodepth2's depth decoder (nearest upsampling, skips, sigmoid heads at 4 scales)."""

    def __init__(self, num_ch_enc: list[int], num_ch_dec: list[int] | None = None, num_scales: int = 4,
                 upsample_mode: str = "bilinear") -> None:
        super().__init__()
        dec = list(num_ch_dec) if num_ch_dec is not None else [16, 32, 64, 128, 256]
        if len(num_ch_enc) != 5 or len(dec) != 5:
            raise ValueError("MonodepthDecoder needs 5 encoder and 5 decoder channel counts")
        if upsample_mode not in ("bilinear", "nearest"):
            raise ValueError(f"upsample_mode must be 'bilinear' or 'nearest', got {upsample_mode!r}")
        self.num_scales = num_scales
        self.upsample_mode = upsample_mode
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):  # index i = level i (built low -> high, used high -> low)
            c_in = num_ch_enc[-1] if i == 4 else dec[i + 1]
            self.upconv0.append(ConvBlock(c_in, dec[i]))
            c_in = dec[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            self.upconv1.append(ConvBlock(c_in, dec[i]))
        self.dispconv = nn.ModuleList([Conv3x3(dec[s], 1) for s in range(num_scales)])

    def forward(self, features: list[Tensor]) -> dict[int, Tensor]:
        out: dict[int, Tensor] = {}
        x = features[-1]
        for i in range(4, -1, -1):
            x = self.upconv0[i](x)
            x = F.interpolate(x, scale_factor=2, mode=self.upsample_mode)
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.upconv1[i](x)
            if i < self.num_scales:
                out[i] = torch.sigmoid(self.dispconv[i](x))
        return dict(sorted(out.items()))


class ResNetDepthNet(DepthNet):
    """Monodepth2 depth network with a ResNet-``num_layers`` encoder.

    Args:
        num_layers: 18, 34, 50, 101 or 152.
        pretrained: load torchvision's ImageNet weights (``IMAGENET1K_V1``) into the encoder.
        weights_path: a local checkpoint (whole net or encoder), or a released model: a folder with
            ``encoder.pth`` + ``depth.pth`` or a list of the two files; loaded after ``pretrained``.
            The :class:`~dcpi.models.weights.LoadReport` is stored in ``self.load_report``.
        strict_load: True: any missing / unexpected / mismatched key is an error; None (default):
            strict for a release folder or list, a warning for a partial load of a single file;
            False: accept a partial load.
        upsample_mode: the decoder's x2 upsampling, "bilinear" (the DCPI-Depth release) or
            "nearest" (Monodepth2's own released models).
        trust_pickled_weights: read a ``weights_path`` file that ``torch.load(weights_only=True)``
            refuses (e.g. an old Lightning checkpoint with pickled hyper-parameters) as a full
            pickle. Unpickling can run code from the file: set it only for files you trust. False
            (default): such a file is an error naming it.
    """

    num_scales = 4

    def __init__(self, num_layers: int = 18, pretrained: bool = False,
                 weights_path: str | list[str] | None = None, strict_load: bool | None = None,
                 upsample_mode: Literal["bilinear", "nearest"] = "bilinear",
                 trust_pickled_weights: bool = False) -> None:
        super().__init__()
        self.num_layers = num_layers
        self.encoder, self.num_ch_enc = build_resnet(num_layers, pretrained)
        self.decoder = MonodepthDecoder(self.num_ch_enc, upsample_mode=upsample_mode)
        if weights_path is not None:
            self.load_weights(weights_path, strict=strict_load, trust_pickled_weights=trust_pickled_weights)

    def _release_decoder_order(self) -> list[str]:
        order = []
        for i in range(4, -1, -1):
            order += [f"upconv0.{i}", f"upconv1.{i}"]
        return order + [f"dispconv.{s}" for s in range(self.decoder.num_scales)]

    def _release_ignored(self, key: str) -> str | None:
        if key.startswith("encoder.fc."):
            return "the ImageNet classifier of Monodepth2's ResnetEncoder, unused by the depth network"
        return None

    def _forward(self, x: Tensor) -> dict[int, Tensor]:
        return self.decoder(resnet_features(self.encoder, (x - 0.45) / 0.225))


class ResNet18DepthNet(ResNetDepthNet):
    """``resnet18``: Monodepth2 with a ResNet-18 encoder (14.3 M parameters).

    Args: as :class:`ResNetDepthNet` (``trust_pickled_weights``: read a ``weights_path`` file that
    ``torch.load(weights_only=True)`` refuses as a full pickle, which can run code from it: only
    for files you trust).
    """

    def __init__(self, pretrained: bool = False, weights_path: str | list[str] | None = None,
                 strict_load: bool | None = None,
                 upsample_mode: Literal["bilinear", "nearest"] = "bilinear",
                 trust_pickled_weights: bool = False) -> None:
        super().__init__(num_layers=18, pretrained=pretrained, weights_path=weights_path, strict_load=strict_load,
                         upsample_mode=upsample_mode, trust_pickled_weights=trust_pickled_weights)


class ResNet50DepthNet(ResNetDepthNet):
    """``resnet50``: Monodepth2 with a ResNet-50 encoder.

    Args: as :class:`ResNetDepthNet` (``trust_pickled_weights``: read a ``weights_path`` file that
    ``torch.load(weights_only=True)`` refuses as a full pickle, which can run code from it: only
    for files you trust).
    """

    def __init__(self, pretrained: bool = False, weights_path: str | list[str] | None = None,
                 strict_load: bool | None = None,
                 upsample_mode: Literal["bilinear", "nearest"] = "bilinear",
                 trust_pickled_weights: bool = False) -> None:
        super().__init__(num_layers=50, pretrained=pretrained, weights_path=weights_path, strict_load=strict_load,
                         upsample_mode=upsample_mode, trust_pickled_weights=trust_pickled_weights)
