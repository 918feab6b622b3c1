"""DIFFNet (Zhou et al., "Self-supervised monocular depth estimation with internal feature
fusion", BMVC 2021): an HRNet-18 encoder and an HR-Depth-style decoder with channel attention,
DCPI-Depth's strongest backbone.

Encoder
    timm's ``hrnet_w18`` built as a raw-feature extractor (``features_only=True,
    feature_location=''``: stem and the four branches, no classification/incre head; parameter
    names are timm's under ``encoder.``).  We run its stages ourselves so that, as in DIFFNet,
    the decoder sees not only the last output of each branch but the outputs of every stage at
    that resolution:

    ======== ====== ==========================================================
    res.     ch.    features (in this order)
    ======== ====== ==========================================================
    H/2      64     stem conv1
    H/4      64+3x18 stem conv2; branch 0 after stage 2, 3, 4
    H/8      3x36   branch 1 after stage 2, 3, 4
    H/16     2x72   branch 2 after stage 3, 4
    H/32     144    branch 3 after stage 4
    ======== ====== ==========================================================

    (The last outputs alone are the familiar [64,18,36,72,144].)  DIFFNet feeds HRNet the raw
    [0,1] image (no ImageNet normalisation); so do we.  DIFFNet's HRNet copy upsamples inside
    the fuse layers bilinearly (align_corners=True) where timm (and the original HRNet) uses
    nearest; ``fuse_upsample="bilinear"`` (default) switches timm's layers to DIFFNet's mode.
Decoder
    Four fusion modules, from coarse to fine.  Each nearest-upsamples (x2) the higher-level
    feature, concatenates it with all skips at the new resolution, applies channel attention
    (global average pool -> FC(C -> C/16, no bias) -> ReLU -> FC(C/16 -> C, no bias) -> sigmoid ->
    channel-wise product) and a 3x3 conv (zero padding, with bias) + ReLU.  Output channels 256
    (at H/16), 128 (H/8), 64 (H/4), 32 (H/2).  Then two Monodepth2 ConvBlocks 32 -> 16, x2
    nearest, 16 -> 16 give the H-resolution feature.  Sigmoid heads (reflection-padded 3x3 conv)
    on the 16-, 32-, 64- and 128-channel features give disparity at scales 0, 1, 2, 3.
Size
    9,562,260 (encoder) + 1,306,840 (decoder) = 10,869,100 parameters.
ImageNet weights
    ``pretrained=True`` loads timm's ``hrnet_w18.ms_in1k`` (the original HRNet release's ImageNet
    weights, which DIFFNet also used).
Released models
    ``weights_path=<folder with encoder.pth + depth.pth>`` (or a list of the two files).  DIFFNet's
    HRNet keys are timm's.  Its ``HRDepthDecoder`` registers every module twice: in the
    ``convs`` ModuleDict (``up_x9_0``, ``up_x9_1``, ``72``, ``36``, ``18``, ``9``,
    ``dispConvScale0..3``) and in the ``decoder`` ModuleList, in that order; ``decoder.<i>`` is
    loaded (the ``convs.*`` copies are listed as ignored; loading into the release's own network
    keeps the ``decoder.*`` values too).  Inside a fusion module ``ca.fc.*`` is our ``fc.*`` and
    ``conv_se`` our ``conv``.
"""
from __future__ import annotations

import timm
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .common import Conv3x3, ConvBlock, DepthNet
from .weights import download_or_explain

__all__ = ["DIFFNet", "HRDepthDecoder", "FusionModule", "build_hrnet18", "hrnet_multistage_features"]

_TIMM_NAME = "hrnet_w18.ms_in1k"


def build_hrnet18(pretrained: bool = False, fuse_upsample: str = "bilinear") -> nn.Module:
    """timm HRNet-W18 raw-feature model; ``fuse_upsample`` sets the mode of its fuse layers'
    upsampling: "bilinear" (align_corners=True, as DIFFNet's HRNet copy) or "nearest" (timm and
    the original HRNet)."""
    if fuse_upsample not in ("bilinear", "nearest"):
        raise ValueError(f"fuse_upsample must be 'bilinear' or 'nearest', got {fuse_upsample!r}")
    kwargs = dict(features_only=True, feature_location="")
    if pretrained:
        net = download_or_explain(
            lambda: timm.create_model(_TIMM_NAME, pretrained=True, **kwargs), f"timm {_TIMM_NAME}"
        )
    else:
        net = timm.create_model(_TIMM_NAME, pretrained=False, **kwargs)
    for m in net.modules():
        if isinstance(m, nn.Upsample):
            m.mode = fuse_upsample
            m.align_corners = True if fuse_upsample == "bilinear" else None
    return net


def _transition(transitions: nn.ModuleList, ys: list[Tensor]) -> list[Tensor]:
    """HRNet transition: existing branches map to themselves, a new branch comes from the last."""
    return [t(ys[i] if i < len(ys) else ys[-1]) for i, t in enumerate(transitions)]


def hrnet_multistage_features(net: nn.Module, x: Tensor) -> list[list[Tensor]]:
    """Run a timm HRNet and collect, per resolution H/2 .. H/32, the features listed above."""
    x = net.act1(net.bn1(net.conv1(x)))
    s2 = x
    x = net.act2(net.bn2(net.conv2(x)))
    stem4 = x
    y2 = net.stage2(_transition(net.transition1, [net.layer1(x)]))
    y3 = net.stage3(_transition(net.transition2, y2))
    y4 = net.stage4(_transition(net.transition3, y3))
    return [
        [s2],
        [stem4, y2[0], y3[0], y4[0]],
        [y2[1], y3[1], y4[1]],
        [y3[2], y4[2]],
        [y4[3]],
    ]


class FusionModule(nn.Module):
    """DIFFNet feature fusion: upsample, concatenate, channel attention, 3x3 conv + ReLU."""

    def __init__(self, high_channels: int, low_channels: int, out_channels: int, reduction: int = 16) -> None:
        super().__init__()
        c = high_channels + low_channels
        self.fc = nn.Sequential(
            nn.Linear(c, c // reduction, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(c // reduction, c, bias=False),
        )
        self.conv = nn.Conv2d(c, out_channels, 3, padding=1)

    def forward(self, high: Tensor, lows: list[Tensor]) -> Tensor:
        x = torch.cat([F.interpolate(high, scale_factor=2, mode="nearest"), *lows], 1)
        w = torch.sigmoid(self.fc(x.mean(dim=(2, 3))))
        x = x * w[:, :, None, None]
        return F.relu(self.conv(x))


class HRDepthDecoder(nn.Module):
    """DIFFNet's decoder on :func:`hrnet_multistage_features` of HRNet-18."""

    def __init__(self) -> None:
        super().__init__()
        self.fuse16 = FusionModule(144, 2 * 72, 256)
        self.fuse8 = FusionModule(256, 3 * 36, 128)
        self.fuse4 = FusionModule(128, 64 + 3 * 18, 64)
        self.fuse2 = FusionModule(64, 64, 32)
        self.up0 = ConvBlock(32, 16)
        self.up1 = ConvBlock(16, 16)
        self.dispconv = nn.ModuleList([Conv3x3(c, 1) for c in (16, 32, 64, 128)])

    def forward(self, feats: list[list[Tensor]]) -> dict[int, Tensor]:
        x16 = self.fuse16(feats[4][0], feats[3])
        x8 = self.fuse8(x16, feats[2])
        x4 = self.fuse4(x8, feats[1])
        x2 = self.fuse2(x4, feats[0])
        x1 = self.up1(F.interpolate(self.up0(x2), scale_factor=2, mode="nearest"))
        return {s: torch.sigmoid(self.dispconv[s](f)) for s, f in enumerate((x1, x2, x4, x8))}


class DIFFNet(DepthNet):
    """``diffnet``: HRNet-18 encoder + DIFFNet decoder (10.9 M parameters).

    Args:
        pretrained: load timm's ``hrnet_w18.ms_in1k`` ImageNet weights into the encoder.
        weights_path: a local checkpoint (whole net, or an HRNet-W18 state dict in timm's naming),
            or a released model: a folder with ``encoder.pth`` + ``depth.pth`` or a list of the two.
        strict_load: True: any missing / unexpected / mismatched key is an error; None (default):
            strict for a release folder or list, a warning for a partial load of a single file;
            False: accept a partial load.
        fuse_upsample: upsampling inside HRNet's fuse layers: "bilinear" (DIFFNet) or "nearest"
            (timm / original HRNet).
        trust_pickled_weights: read a ``weights_path`` file that ``torch.load(weights_only=True)``
            refuses (e.g. an old Lightning checkpoint with pickled hyper-parameters) as a full
            pickle. Unpickling can run code from the file: set it only for files you trust. False
            (default): such a file is an error naming it.
    """

    num_scales = 4
    _RELEASE_ORDER = ("up0", "up1", "fuse16", "fuse8", "fuse4", "fuse2",
                      "dispconv.0", "dispconv.1", "dispconv.2", "dispconv.3")
    _RELEASE_NAMES = ("up_x9_0", "up_x9_1", "72", "36", "18", "9",
                      "dispConvScale0", "dispConvScale1", "dispConvScale2", "dispConvScale3")

    def __init__(self, pretrained: bool = False, weights_path: str | list[str] | None = None,
                 strict_load: bool | None = None, fuse_upsample: str = "bilinear",
                 trust_pickled_weights: bool = False) -> None:
        super().__init__()
        self.encoder = build_hrnet18(pretrained, fuse_upsample)
        self.decoder = HRDepthDecoder()
        if weights_path is not None:
            self.load_weights(weights_path, strict=strict_load, trust_pickled_weights=trust_pickled_weights)

    def _release_decoder_order(self) -> list[str]:
        return list(self._RELEASE_ORDER)

    def _release_decoder_aliases(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self._RELEASE_NAMES)}

    def _release_subkey(self, rest: str) -> str:
        if rest.startswith("ca.fc."):
            return "fc." + rest[len("ca.fc."):]
        if rest.startswith("conv_se."):
            return "conv." + rest[len("conv_se."):]
        return rest

    def _forward(self, x: Tensor) -> dict[int, Tensor]:
        return self.decoder(hrnet_multistage_features(self.encoder, x))
