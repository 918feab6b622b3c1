"""Lite-Mono (Zhang et al., "Lite-Mono: a lightweight CNN and Transformer architecture for
self-supervised monocular depth estimation", CVPR 2023), DCPI-Depth's lightweight backbones.

Variants (channels, blocks per stage, parameters of encoder + decoder, ours / official release):

================= ============== ========== ===========================
name              channels       blocks     parameters
================= ============== ========== ===========================
lite-mono         [48,80,128]    [4,4,10]   3,071,675 / 3,074,747
lite-mono-small   [48,80,128]    [4,4,7]    2,474,555 / 2,476,859
lite-mono-tiny    [32,64,128]    [4,4,7]    2,145,547 / 2,147,659
lite-mono-8m      [64,128,224]   [4,4,10]   8,770,667 / 8,775,851
================= ============== ========== ===========================

The difference (0.06-0.10 %) is exactly the release's CDC-block LayerNorm, which is built but
never used in its forward pass; we do not build it.  Loading a release folder lists its keys
(``stages.i.j.norm.*`` of the CDC blocks) under ``LoadReport.ignored``; loading the encoder file
alone shows them as unexpected.

Released models
    ``weights_path=<folder with encoder.pth + depth.pth>`` (or a list of the two files).  The
    encoder keys are the release's own; the decoder's ``decoder.<i>`` follow its creation order
    upconv(2,0), upconv(2,1), upconv(1,0), upconv(1,1), upconv(0,0), upconv(0,1), dispconv(0..2).
    With ``dilations="auto"``, a release stored at 192x640 or 320x1024 pins the dilation table of
    that size (the release builds the network for the size in encoder.pth), whatever the input.

Encoder
    Input normalised inside as ``(x - 0.45) / 0.225``.  Stem: 3x3 conv stride 2 + BN + GELU, two
    3x3 convs + BN + GELU (H/2), then the average-pooled image is concatenated and a 3x3 conv
    stride 2 (no BN, no bias) gives H/4.  Three stages at H/4, H/8, H/16.  Between stages, the
    input and the output of the previous stage and the average-pooled image at that resolution
    (3x3 average pools, stride 2, applied repeatedly) are concatenated and downsampled by a 3x3
    stride-2 conv.  Within a stage all blocks but the last are CDC blocks (dilated depthwise 3x3
    conv -> BN -> Linear C->6C -> GELU -> Linear 6C->C -> layer scale (1e-6) -> DropPath,
    residual); the last is an LGFI block: (Fourier positional encoding, stage 1 only) ->
    LayerNorm -> cross-covariance attention (XCA, 8 heads, learnt temperature) -> layer scale,
    residual; then LayerNorm -> Linear C->6C -> GELU -> Linear -> layer scale -> DropPath,
    residual.  DropPath rates rise linearly from 0 to ``drop_path_rate`` (0.2) over all blocks.
    Convs and Linears are Kaiming-normal (fan_out) initialised.  Parameter names follow the
    official release (``downsample_layers``, ``stem2``, ``stages.i.j.ddwconv.conv`` ...), so its
    ImageNet checkpoint loads through ``weights_path``.
Decoder
    Channels ``enc // 2``; three levels from H/16: ConvBlock, bilinear x2, concatenation with
    the encoder skip (none at the last level), ConvBlock; a 3x3 conv head whose output is
    bilinearly upsampled x2 before the sigmoid, so disparity at scale s has resolution H/2^s,
    s = 0, 1, 2.  Truncated-normal (std 0.02) init, zero biases.

Dilation rule (any H, W divisible by 32)
    The official code builds only 192x640 and 320x1024 models, through hard-coded dilation
    tables, one dilation per CDC block:

    * 192x640 ("small" table): depth-10 variants [1,2,3] [1,2,3] [1,2,3,1,2,3,2,4,6]; depth-7
      variants [1,2,3] [1,2,3] [1,2,3,2,4,6];
    * 320x1024 ("large" table): the same with 3 -> 5 and 6 -> 10 (lite-mono-8m keeps the small
      table at both resolutions, as in the release).

    Dilation does not change the weights, so we choose it at run time from the actual input:
    with ``dilations="auto"`` (default) the large table is used when the stage-3 feature map is
    at least 20x64 (i.e. input >= 320x1024, both sides), the small table otherwise;
    ``dilations="192x640"`` / ``"320x1024"`` force a table.  Then each dilation is clamped per
    axis to what the block's feature map supports: ``d_axis = max(1, min(d, n_axis - 1))`` for a
    map n_axis pixels long, since with ``d >= n_axis`` every off-centre tap of the 3x3 kernel
    along that axis would fall into the zero padding.  At 192x640 and 320x1024 no clamp is
    active, so both official resolutions reproduce the release exactly.
"""
from __future__ import annotations

import logging
import math
import re

import torch
from timm.layers import DropPath, trunc_normal_
from torch import Tensor, nn
from torch.nn import functional as F

from .common import Conv3x3, ConvBlock, DepthNet

log = logging.getLogger("dcpi.models")

_CDC_NORM = re.compile(r"^(?:encoder\.)?stages\.(\d+)\.(\d+)\.norm\.(?:weight|bias)$")

__all__ = ["LiteMono", "LiteMonoEncoder", "LiteMonoDecoder", "LITE_MONO_VARIANTS", "PUBLISHED_PARAMETERS",
           "lite_mono_dilations"]

# name: (channels, blocks per stage)
LITE_MONO_VARIANTS: dict[str, tuple[list[int], list[int]]] = {
    "lite-mono": ([48, 80, 128], [4, 4, 10]),
    "lite-mono-small": ([48, 80, 128], [4, 4, 7]),
    "lite-mono-tiny": ([32, 64, 128], [4, 4, 7]),
    "lite-mono-8m": ([64, 128, 224], [4, 4, 10]),
}

# Reference totals (encoder + decoder) of the official release.
PUBLISHED_PARAMETERS: dict[str, int] = {
    "lite-mono": 3_074_747,
    "lite-mono-small": 2_476_859,
    "lite-mono-tiny": 2_147_659,
    "lite-mono-8m": 8_775_851,
}

_SMALL_TABLE = {
    10: [[1, 2, 3], [1, 2, 3], [1, 2, 3, 1, 2, 3, 2, 4, 6]],
    7: [[1, 2, 3], [1, 2, 3], [1, 2, 3, 2, 4, 6]],
}
_DILATION_TABLES = ("auto", "192x640", "320x1024")


def _check_variant(variant: str) -> None:
    if variant not in LITE_MONO_VARIANTS:
        raise ValueError(f"unknown Lite-Mono variant {variant!r}; valid variants: {', '.join(LITE_MONO_VARIANTS)}")


def _large(table: list[list[int]]) -> list[list[int]]:
    return [[{3: 5, 6: 10}.get(d, d) for d in stage] for stage in table]


def lite_mono_dilations(variant: str, table: str) -> list[list[int]]:
    """The dilation table ("192x640" or "320x1024") of a variant, one list per stage."""
    _, depth = LITE_MONO_VARIANTS[variant]
    small = _SMALL_TABLE[depth[2]]
    if table == "320x1024" and variant != "lite-mono-8m":
        return _large(small)
    return [list(s) for s in small]


class _ConvBNAct(nn.Module):
    """Conv (no bias) with optional BN + GELU; attribute names follow the release."""

    def __init__(self, c_in: int, c_out: int, stride: int, bn_act: bool) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn_act = bn_act
        if bn_act:
            self.bn_gelu = nn.Sequential()
            self.bn_gelu.add_module("bn", nn.BatchNorm2d(c_out))
            self.bn_gelu.add_module("act", nn.GELU())

    def forward(self, x: Tensor) -> Tensor:
        x = self.conv(x)
        return self.bn_gelu(x) if self.bn_act else x


class _DepthwiseDilated(nn.Module):
    """Depthwise 3x3 conv whose dilation is given at call time (weights do not depend on it)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(dim, dim, 3, padding=1, groups=dim, bias=False)

    def forward(self, x: Tensor, dilation: tuple[int, int]) -> Tensor:
        return F.conv2d(x, self.conv.weight, None, 1, dilation, dilation, x.shape[1])


class CDCBlock(nn.Module):
    """One dilated convolution of the Consecutive Dilated Convolutions (CDC) module."""

    def __init__(self, dim: int, dilation: int, drop_path: float, layer_scale: float, expansion: int) -> None:
        super().__init__()
        self.dilation = dilation
        self.ddwconv = _DepthwiseDilated(dim)
        self.bn1 = nn.BatchNorm2d(dim)
        self.pwconv1 = nn.Linear(dim, expansion * dim)
        self.act = nn.GELU()
        self.pwconv2 = nn.Linear(expansion * dim, dim)
        self.gamma = nn.Parameter(layer_scale * torch.ones(dim))
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()

    def forward(self, x: Tensor, dilation: tuple[int, int] | None = None) -> Tensor:
        d = dilation if dilation is not None else (self.dilation, self.dilation)
        y = self.bn1(self.ddwconv(x, d)).permute(0, 2, 3, 1)
        y = self.gamma * self.pwconv2(self.act(self.pwconv1(y)))
        return x + self.drop_path(y.permute(0, 3, 1, 2))


class FourierPositionalEncoding(nn.Module):
    """Sine/cosine encoding of normalised (row, column) positions, projected by a 1x1 conv."""

    def __init__(self, dim: int, hidden_dim: int = 32, temperature: float = 10000.0) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.temperature = temperature
        self.token_projection = nn.Conv2d(2 * hidden_dim, dim, 1)

    def forward(self, h: int, w: int) -> Tensor:
        """(1, dim, h, w) encoding (broadcast over the batch)."""
        dev = self.token_projection.weight.device
        dtype = self.token_projection.weight.dtype
        eps, scale = 1e-6, 2 * math.pi
        ys = torch.arange(1, h + 1, device=dev, dtype=torch.float32) / (h + eps) * scale
        xs = torch.arange(1, w + 1, device=dev, dtype=torch.float32) / (w + eps) * scale
        k = torch.arange(self.hidden_dim, device=dev, dtype=torch.float32)
        freq = self.temperature ** (2 * torch.div(k, 2, rounding_mode="floor") / self.hidden_dim)

        def enc(p: Tensor) -> Tensor:  # (n,) -> (n, hidden): sin on even, cos on odd slots
            a = p[:, None] / freq
            return torch.stack([a[:, 0::2].sin(), a[:, 1::2].cos()], dim=2).flatten(1)

        ey = enc(ys)[:, None, :].expand(h, w, self.hidden_dim)
        ex = enc(xs)[None, :, :].expand(h, w, self.hidden_dim)
        pos = torch.cat([ey, ex], dim=2).permute(2, 0, 1).unsqueeze(0).to(dtype)
        return self.token_projection(pos)


class XCA(nn.Module):
    """Cross-covariance attention (El-Nouby et al., XCiT, 2021): attention over channels."""

    def __init__(self, dim: int, num_heads: int = 8, qkv_bias: bool = True) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"XCA: dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.temperature = nn.Parameter(torch.ones(num_heads, 1, 1))
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:  # x: (B, N, C)
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 4, 1)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, heads, C/heads, N)
        q = F.normalize(q, dim=-1)
        k = F.normalize(k, dim=-1)
        attn = (q @ k.transpose(-2, -1) * self.temperature).softmax(dim=-1)
        out = (attn @ v).permute(0, 3, 1, 2).reshape(b, n, c)
        return self.proj(out)


class LGFI(nn.Module):
    """Local-Global Features Interaction block (XCA + inverted bottleneck)."""

    def __init__(self, dim: int, drop_path: float, layer_scale: float, expansion: int, use_pos_emb: bool,
                 num_heads: int) -> None:
        super().__init__()
        self.pos_embd = FourierPositionalEncoding(dim) if use_pos_emb else None
        self.norm_xca = nn.LayerNorm(dim, eps=1e-6)
        self.gamma_xca = nn.Parameter(layer_scale * torch.ones(dim))
        self.xca = XCA(dim, num_heads=num_heads, qkv_bias=True)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.pwconv1 = nn.Linear(dim, expansion * dim)
        self.act = nn.GELU()
        self.pwconv2 = nn.Linear(expansion * dim, dim)
        self.gamma = nn.Parameter(layer_scale * torch.ones(dim))
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()

    def forward(self, x: Tensor, dilation: tuple[int, int] | None = None) -> Tensor:
        b, c, h, w = x.shape
        t = x.flatten(2).transpose(1, 2)  # (B, N, C)
        if self.pos_embd is not None:
            t = t + self.pos_embd(h, w).flatten(2).transpose(1, 2)
        t = t + self.gamma_xca * self.xca(self.norm_xca(t))
        y = self.gamma * self.pwconv2(self.act(self.pwconv1(self.norm(t))))
        y = y.transpose(1, 2).reshape(b, c, h, w)
        return x + self.drop_path(y)


class _AvgPoolN(nn.Module):
    def __init__(self, times: int) -> None:
        super().__init__()
        self.times = times

    def forward(self, x: Tensor) -> Tensor:
        for _ in range(self.times):
            x = F.avg_pool2d(x, 3, stride=2, padding=1)
        return x


class LiteMonoEncoder(nn.Module):
    """Lite-Mono encoder; returns features at H/4, H/8, H/16 (see module docstring)."""

    def __init__(self, variant: str = "lite-mono", drop_path_rate: float = 0.2, dilations: str = "auto",
                 layer_scale_init: float = 1e-6, expansion: int = 6, num_heads: int = 8) -> None:
        super().__init__()
        _check_variant(variant)
        if dilations not in _DILATION_TABLES:
            raise ValueError(f"dilations must be one of {list(_DILATION_TABLES)}, got {dilations!r}")
        self.variant = variant
        self.dilations = dilations
        dims, depth = LITE_MONO_VARIANTS[variant]
        self.dims = list(dims)
        self.depth = list(depth)
        self.num_ch_enc = list(dims)
        self.tables = {t: lite_mono_dilations(variant, t) for t in ("192x640", "320x1024")}

        self.downsample_layers = nn.ModuleList()
        self.downsample_layers.append(nn.Sequential(
            _ConvBNAct(3, dims[0], 2, True), _ConvBNAct(dims[0], dims[0], 1, True), _ConvBNAct(dims[0], dims[0], 1, True)
        ))
        self.stem2 = nn.Sequential(_ConvBNAct(dims[0] + 3, dims[0], 2, False))
        for i in range(2):
            self.downsample_layers.append(nn.Sequential(_ConvBNAct(2 * dims[i] + 3, dims[i + 1], 2, False)))
        self.input_downsample = nn.ModuleList([_AvgPoolN(i) for i in range(1, 5)])

        rates = torch.linspace(0, drop_path_rate, sum(depth)).tolist()
        small = self.tables["192x640"]
        self.stages = nn.ModuleList()
        cur = 0
        for i in range(3):
            blocks: list[nn.Module] = []
            for j in range(depth[i]):
                if j == depth[i] - 1:
                    blocks.append(LGFI(dims[i], rates[cur + j], layer_scale_init, expansion, use_pos_emb=(i == 0),
                                       num_heads=num_heads))
                else:
                    blocks.append(CDCBlock(dims[i], small[i][j], rates[cur + j], layer_scale_init, expansion))
            self.stages.append(nn.ModuleList(blocks))
            cur += depth[i]
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.LayerNorm, nn.BatchNorm2d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def table_for(self, height: int, width: int) -> str:
        """Which dilation table an input of height x width uses (see the module docstring)."""
        if self.dilations != "auto":
            return self.dilations
        return "320x1024" if (height // 16 >= 20 and width // 16 >= 64) else "192x640"

    def effective_dilations(self, height: int, width: int) -> list[list[tuple[int, int]]]:
        """Per-block (row, column) dilations used for an input of height x width."""
        table = self.tables[self.table_for(height, width)]
        out = []
        for i, stage in enumerate(table):
            h = math.ceil(height / 2 ** (i + 2))
            w = math.ceil(width / 2 ** (i + 2))
            out.append([(max(1, min(d, h - 1)), max(1, min(d, w - 1))) for d in stage])
        return out

    def _run_stage(self, i: int, x: Tensor, dil: list[tuple[int, int]]) -> Tensor:
        for j, block in enumerate(self.stages[i]):
            x = block(x, dil[j] if j < len(dil) else None)
        return x

    def forward(self, x: Tensor) -> list[Tensor]:
        dil = self.effective_dilations(x.shape[-2], x.shape[-1])
        x = (x - 0.45) / 0.225
        pooled = [pool(x) for pool in self.input_downsample[:3]]
        x = self.downsample_layers[0](x)
        x = self.stem2(torch.cat([x, pooled[0]], 1))
        features = []
        stage_in = x
        x = self._run_stage(0, x, dil[0])
        features.append(x)
        for i in (1, 2):
            x = self.downsample_layers[i](torch.cat([stage_in, x, pooled[i]], 1))
            stage_in = x
            x = self._run_stage(i, x, dil[i])
            features.append(x)
        return features


class LiteMonoDecoder(nn.Module):
    """Lite-Mono depth decoder: channels enc//2, bilinear upsampling, 3 scales."""

    def __init__(self, num_ch_enc: list[int]) -> None:
        super().__init__()
        enc = list(num_ch_enc)
        dec = [c // 2 for c in enc]
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(3):
            c_in = enc[-1] if i == 2 else dec[i + 1]
            self.upconv0.append(ConvBlock(c_in, dec[i]))
            self.upconv1.append(ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i]))
        self.dispconv = nn.ModuleList([Conv3x3(dec[s], 1) for s in range(3)])
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    def forward(self, features: list[Tensor]) -> dict[int, Tensor]:
        out: dict[int, Tensor] = {}
        x = features[-1]
        for i in (2, 1, 0):
            x = F.interpolate(self.upconv0[i](x), scale_factor=2, mode="bilinear")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.upconv1[i](x)
            d = F.interpolate(self.dispconv[i](x), scale_factor=2, mode="bilinear")
            out[i] = torch.sigmoid(d)
        return dict(sorted(out.items()))


class LiteMono(DepthNet):
    """Lite-Mono depth network (3 disparity scales).

    Args:
        variant: "lite-mono", "lite-mono-small", "lite-mono-tiny" or "lite-mono-8m".
        pretrained: Lite-Mono's ImageNet weights are distributed only by its authors (not via
            timm / torchvision); True raises a RuntimeError that says to pass the downloaded
            file as ``weights_path`` (its keys match this encoder).
        weights_path: a local checkpoint: the whole net, or the official encoder / ImageNet file; or
            a released model: a folder with ``encoder.pth`` + ``depth.pth`` or a list of the two.
        strict_load: True: any missing / unexpected / mismatched key is an error; None (default):
            strict for a release folder or list, a warning for a partial load of a single file;
            False: accept a partial load.
        drop_path_rate: stochastic depth, linearly increasing to this value (release: 0.2).
        dilations: "auto" (rule in the module docstring), "192x640" or "320x1024".
        trust_pickled_weights: read a ``weights_path`` file that ``torch.load(weights_only=True)``
            refuses (e.g. an old Lightning checkpoint with pickled hyper-parameters) as a full
            pickle. Unpickling can run code from the file: set it only for files you trust. False
            (default): such a file is an error naming it.
    """

    num_scales = 3

    def __init__(self, variant: str = "lite-mono", pretrained: bool = False,
                 weights_path: str | list[str] | None = None, strict_load: bool | None = None,
                 drop_path_rate: float = 0.2, dilations: str = "auto",
                 trust_pickled_weights: bool = False) -> None:
        super().__init__()
        _check_variant(variant)
        if pretrained and weights_path is None:
            raise RuntimeError(
                f"ImageNet weights for {variant} cannot be downloaded through timm or torchvision: the "
                "Lite-Mono authors distribute them as a separate file. Download it and pass "
                "weights_path=<file> (pretrained=True is then not needed), or use pretrained=False."
            )
        self.variant = variant
        self.encoder = LiteMonoEncoder(variant, drop_path_rate=drop_path_rate, dilations=dilations)
        self.decoder = LiteMonoDecoder(self.encoder.num_ch_enc)
        if weights_path is not None:
            self.load_weights(weights_path, strict=strict_load, trust_pickled_weights=trust_pickled_weights)

    def _forward(self, x: Tensor) -> dict[int, Tensor]:
        return self.decoder(self.encoder(x))

    def _release_decoder_order(self) -> list[str]:
        order = []
        for i in (2, 1, 0):
            order += [f"upconv0.{i}", f"upconv1.{i}"]
        return order + [f"dispconv.{s}" for s in range(3)]

    def _release_ignored(self, key: str) -> str | None:
        m = _CDC_NORM.match(key)
        if m is not None:
            i, j = int(m[1]), int(m[2])
            if i < 3 and j < self.encoder.depth[i] - 1:  # a CDC block (the last one of a stage is LGFI)
                return "LayerNorm of a CDC block: built by the release, unused in its forward pass"
        return None

    def _on_release_size(self, height: int, width: int) -> None:
        table = f"{height}x{width}"
        if self.encoder.dilations == "auto" and table in self.encoder.tables:
            self.encoder.dilations = table
            log.info("%s: dilation table %s, the size stored in the released encoder.pth", self.variant, table)
