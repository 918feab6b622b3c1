"""Optical-flow networks that provide DCPI-Depth's dense correspondence prior.

Every FlowNet has ``forward(img_t, img_s) -> F_{t->s}`` (B,2,H,W), in pixels at the input
resolution, with ``p_s = p_t + F(p_t)``; channel 0 is the horizontal (u, column) displacement,
channel 1 the vertical (v, row) one; images are (B,3,H,W) in [0,1].  The boolean property
``trainable`` tells whether the network can be optimised (for the bidirectional stereo-
consistency adaptation, BSCA).  A network that is not trainable has ``requires_grad=False`` on
all parameters, stays in eval mode whatever ``.train()`` is called with, and runs under
``torch.no_grad()``; :meth:`FlowNet.set_trainable` switches it.

``raft_large`` / ``raft_small`` -- torchvision's RAFT (Teed & Deng, ECCV 2020)
    Weights by enum name (``weights``), default ``C_T_SKHT_K_V2`` for raft_large (the KITTI
    fine-tuned model) and ``C_T_V2`` for raft_small (the only ones it has are C_T_V1 / C_T_V2);
    ``weights=None`` or ``"none"`` gives a random init (no download), ``weights_path`` a local
    torchvision-format state dict.  Images are mapped [0,1] -> [-1,1] as torchvision expects,
    replicate-padded (symmetrically) to a multiple of 8 and the flow is cropped back.  Inputs
    under 128 px in H or W are rejected (torchvision's RAFT gives NaN there: its 4-level
    correlation pyramid at 1/8 resolution collapses).  ``num_flow_updates`` defaults to 24, the
    number of GRU iterations of the official RAFT KITTI evaluation (torchvision's own default is
    12).  When trainable, BatchNorm layers stay frozen by default (``freeze_bn``), as RAFT's own
    fine-tuning does.  The last flow prediction is returned.

    ``weights_path`` also takes a princeton-vl RAFT file (the layout of the original RAFT code,
    which the official DCPI-Depth release uses for its prior, e.g. ``raft-kitti.pth``, with or
    without DataParallel's ``module.`` prefix); it is recognised by its keys (``fnet.``, ``cnet.``,
    ``update_block.gru.``) and translated into torchvision's names (:func:`convert_princeton_raft`),
    strictly by default.  torchvision's RAFT is the same network (its weights were ported from
    those files), so the flow agrees with the original code's ``raft(255*a, 255*b, iters=N,
    test_mode=True)[1]`` for inputs whose sides are multiples of 8 (elsewhere the original pads
    in its own way, we replicate-pad symmetrically).

``opencv_dis`` -- OpenCV's DIS optical flow (Kroeger et al., "Fast optical flow using dense
inverse search", ECCV 2016)
    Computed on the CPU per sample on 8-bit grey images (``cv2.COLOR_RGB2GRAY``), no gradient,
    no weights; ``preset`` is "ultrafast", "fast" or "medium".  This is the CPU default: it makes
    the correspondence prior (and BSCA, with ``refine=True``) usable without pretrained weights.
    With ``refine=True`` a small trainable CNN predicts a residual added to the DIS prior, from
    ``[img_t, img_s warped by the prior, their difference, prior / 32]``; its last conv is
    zero-initialised so at the start the output equals the prior exactly.
"""
from __future__ import annotations

import logging
import re

import cv2
import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .record import RecordsInit
from .weights import Conversion, LoadReport, download_or_explain, load_weights

__all__ = ["FlowNet", "RAFTFlowNet", "DISFlowNet", "RAFT_DEFAULT_WEIGHTS", "DIS_PRESETS", "convert_princeton_raft",
           "is_princeton_raft"]

log = logging.getLogger("dcpi.models")

RAFT_DEFAULT_WEIGHTS = {"raft_large": "C_T_SKHT_K_V2", "raft_small": "C_T_V2"}
DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
_RAFT_MIN_SIZE = 128


# princeton-vl RAFT (large) -> torchvision raft_large key names
_PV_ENCODERS = {"fnet.": "feature_encoder.", "cnet.": "context_encoder."}
_PV_ENCODER_TOP = {"conv1.": "convnormrelu.0.", "norm1.": "convnormrelu.1.", "conv2.": "conv."}
_PV_BLOCK = re.compile(r"^(layer\d+\.\d+\.)(conv1|norm1|conv2|norm2|norm3|downsample)\.(.+)$")
_PV_BLOCK_PARTS = {"conv1": "convnormrelu1.0", "norm1": "convnormrelu1.1", "conv2": "convnormrelu2.0",
                   "norm2": "convnormrelu2.1", "downsample": "downsample"}
_PV_UPDATE = {
    "update_block.encoder.convc1.": "update_block.motion_encoder.convcorr1.0.",
    "update_block.encoder.convc2.": "update_block.motion_encoder.convcorr2.0.",
    "update_block.encoder.convf1.": "update_block.motion_encoder.convflow1.0.",
    "update_block.encoder.convf2.": "update_block.motion_encoder.convflow2.0.",
    "update_block.encoder.conv.": "update_block.motion_encoder.conv.0.",
    "update_block.flow_head.": "update_block.flow_head.",
    "update_block.mask.0.": "mask_predictor.convrelu.0.",
    "update_block.mask.2.": "mask_predictor.conv.",
}
_PV_GRU = re.compile(r"^update_block\.gru\.conv([zrq])([12])\.(.+)$")


def is_princeton_raft(sd: dict[str, Tensor]) -> bool:
    """Whether a state dict (``module.`` already removed) is in princeton-vl RAFT's layout."""
    return any(k.startswith(("fnet.", "cnet.", "update_block.gru.", "update_block.encoder.")) for k in sd)


def convert_princeton_raft(sd: dict[str, Tensor]) -> Conversion:
    """princeton-vl RAFT (``RAFT`` of the original code, large model) -> torchvision ``raft_large``.

    The original ResidualBlock registers its shortcut BatchNorm twice, as ``norm3`` and as
    ``downsample.1``; ``downsample.1`` is loaded (it is what ``load_state_dict`` into the original
    network keeps) and ``norm3`` is listed as ignored.  Unknown keys pass through unchanged (and
    are reported as unexpected).
    """
    out: dict[str, Tensor] = {}
    ignored: dict[str, str] = {}
    differ: list[str] = []
    for k, v in sd.items():
        new: str | None = None
        for src, dst in _PV_ENCODERS.items():
            if not k.startswith(src):
                continue
            rest = k[len(src):]
            m = _PV_BLOCK.match(rest)
            if m is not None:
                if m[2] == "norm3":
                    alias = f"{src}{m[1]}downsample.1.{m[3]}"
                    ignored[k] = f"the same BatchNorm as {alias} (registered twice in RAFT's ResidualBlock)"
                    if alias in sd and not (sd[alias].shape == v.shape and torch.equal(sd[alias], v)):
                        differ.append(k)
                    elif alias not in sd:
                        out[f"{dst}{m[1]}downsample.1.{m[3]}"] = v
                    new = ""
                else:
                    new = f"{dst}{m[1]}{_PV_BLOCK_PARTS[m[2]]}.{m[3]}"
            else:
                for a, b in _PV_ENCODER_TOP.items():
                    if rest.startswith(a):
                        new = dst + b + rest[len(a):]
                        break
            break
        if new is None:
            for src, dst in _PV_UPDATE.items():
                if k.startswith(src):
                    new = dst + k[len(src):]
                    break
        if new is None:
            m = _PV_GRU.match(k)
            if m is not None:
                new = f"update_block.recurrent_block.convgru{m[2]}.conv{m[1]}.{m[3]}"
        if new == "":
            continue
        out[new if new is not None else k] = v
    if differ:
        log.warning("%d norm3.* entries (e.g. %s) differ from their downsample.1.* twins although each pair is one "
                    "BatchNorm in RAFT; the downsample.1.* values are loaded (loading into the original network "
                    "keeps those too)", len(differ), differ[0])
    return Conversion(out, ignored)


def _check_pair(img_t: Tensor, img_s: Tensor, name: str) -> None:
    if img_t.dim() != 4 or img_t.shape[1] != 3 or img_t.shape != img_s.shape:
        raise ValueError(f"{name} expects two (B,3,H,W) images of equal shape, got "
                         f"{tuple(img_t.shape)} and {tuple(img_s.shape)}")


class FlowNet(RecordsInit):
    """Base class; subclasses implement ``_flow(img_t, img_s)``. It records its constructor arguments
    (:mod:`dcpi.models.record`), so a checkpoint can rebuild it. A subclass that sets
    ``freeze_bn`` keeps its BatchNorm layers in eval mode while it trains (RAFT's recipe)."""

    freeze_bn: bool = False

    def __init__(self, trainable: bool = False) -> None:
        super().__init__()
        self._trainable = bool(trainable)
        self.load_report: LoadReport | None = None

    @property
    def trainable(self) -> bool:
        """Whether the network has parameters that may be optimised (BSCA)."""
        return self._trainable and any(True for _ in self.parameters())

    def set_trainable(self, flag: bool) -> FlowNet:
        self._trainable = bool(flag)
        self._apply_trainable()
        return self

    def _apply_trainable(self) -> None:
        for p in self.parameters():
            p.requires_grad_(self._trainable)
        self.train(self.training)

    def train(self, mode: bool = True) -> FlowNet:
        super().train(mode and self._trainable)
        if self.freeze_bn:
            for m in self.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def forward(self, img_t: Tensor, img_s: Tensor) -> Tensor:
        """``F_{t->s}`` (B,2,H,W) float32, computed in float32 whatever the trainer's precision:
        autocast is off inside and the frames are cast to float32. The release runs RAFT in fp32
        (its mixed precision off), and the flow feeds the geometry (eqs. 3-7, 16), where a 16-bit
        flow loses the sub-pixel precision that triangulation needs."""
        _check_pair(img_t, img_s, type(self).__name__)
        with torch.autocast(img_t.device.type, enabled=False):
            img_t, img_s = img_t.float(), img_s.float()
            if self.trainable and torch.is_grad_enabled():
                return self._flow(img_t, img_s).float()
            with torch.no_grad():
                return self._flow(img_t, img_s).float()

    def _flow(self, img_t: Tensor, img_s: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


class RAFTFlowNet(FlowNet):
    """torchvision RAFT wrapper (see the module docstring).

    Args:
        variant: "raft_large" or "raft_small".
        weights: a torchvision weight-enum name ("C_T_SKHT_K_V2", ...), "default" for the
            variant's default, or None / "none" for random initialisation.
        weights_path: a local RAFT state dict, in torchvision's format or princeton-vl's (e.g. the
            release's ``raft-kitti.pth``); then ``weights`` is ignored.
        num_flow_updates: GRU iterations (24 = official RAFT KITTI setting).
        trainable: allow gradients (BSCA); False freezes it (eval mode, no grad).
        freeze_bn: keep BatchNorm layers in eval mode even when training.
        strict_load: True: any missing / unexpected / mismatched key is an error; None (default):
            strict for a princeton-vl file, a warning for a partial load of a torchvision file;
            False: accept a partial load.
        trust_pickled_weights: read a ``weights_path`` file that ``torch.load(weights_only=True)``
            refuses (e.g. an old Lightning checkpoint with pickled hyper-parameters) as a full
            pickle. Unpickling can run code from the file: set it only for files you trust. False
            (default): such a file is an error naming it.
    """

    def __init__(self, variant: str = "raft_large", weights: str | None = "default",
                 weights_path: str | None = None, num_flow_updates: int = 24, trainable: bool = False,
                 freeze_bn: bool = True, strict_load: bool | None = None,
                 trust_pickled_weights: bool = False) -> None:
        super().__init__(trainable)
        from torchvision.models import optical_flow as of

        builders = {"raft_large": (of.raft_large, of.Raft_Large_Weights),
                    "raft_small": (of.raft_small, of.Raft_Small_Weights)}
        if variant not in builders:
            raise ValueError(f"unknown RAFT variant {variant!r}; valid: {sorted(builders)}")
        if num_flow_updates < 1:
            raise ValueError(f"num_flow_updates must be >= 1, got {num_flow_updates}")
        build, enum = builders[variant]
        self.variant = variant
        self.num_flow_updates = int(num_flow_updates)
        self.freeze_bn = freeze_bn
        valid = [n for n in enum.__members__ if n != "DEFAULT"]
        name = None if weights is None or str(weights).lower() == "none" else str(weights)
        if name is not None and name.lower() == "default":
            name = RAFT_DEFAULT_WEIGHTS[variant]
        if name is not None and name not in valid:
            raise ValueError(f"unknown weights {weights!r} for {variant}; valid: {valid}, 'default' or None")
        self.weights_name = None if weights_path is not None else name
        if weights_path is None and name is not None:
            w = enum[name]
            self.model = download_or_explain(lambda: build(weights=w, progress=False), f"torchvision {variant} {name}")
        else:
            self.model = build(weights=None)
        if weights_path is not None:
            self.load_report = load_weights(
                self.model, weights_path, strict=strict_load, convert=self._convert, is_release_layout=is_princeton_raft,
                layout_is_release_form=True, prefixes=("",), what=f"RAFTFlowNet({variant})",
                trust_pickled_weights=trust_pickled_weights,
            )
        self._apply_trainable()

    def _convert(self, sd: dict[str, Tensor]) -> Conversion:
        if self.variant != "raft_large":
            raise ValueError(f"this is a princeton-vl RAFT checkpoint; its conversion is implemented for "
                             f"variant='raft_large' (the paper's prior), not {self.variant!r}")
        return convert_princeton_raft(sd)

    def _flow(self, img_t: Tensor, img_s: Tensor) -> Tensor:
        h, w = img_t.shape[-2:]
        if h < _RAFT_MIN_SIZE or w < _RAFT_MIN_SIZE:
            raise ValueError(f"RAFT needs images of at least {_RAFT_MIN_SIZE}x{_RAFT_MIN_SIZE} pixels "
                             f"(torchvision's RAFT returns NaN below that), got {h}x{w}")
        ph, pw = (-h) % 8, (-w) % 8
        pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)  # left, right, top, bottom

        def prep(x: Tensor) -> Tensor:
            x = x.float() * 2.0 - 1.0
            return F.pad(x, pad, mode="replicate") if (ph or pw) else x

        flows = self.model(prep(img_t), prep(img_s), num_flow_updates=self.num_flow_updates)
        flow = flows[-1]
        return flow[:, :, pad[2]:pad[2] + h, pad[0]:pad[0] + w]


class FlowRefiner(nn.Module):
    """Small residual CNN on top of a flow prior; zero-initialised output layer."""

    def __init__(self, hidden: int = 32, flow_scale: float = 32.0) -> None:
        super().__init__()
        self.flow_scale = flow_scale
        self.body = nn.Sequential(
            nn.Conv2d(11, hidden, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=2, dilation=2), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=4, dilation=4), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
        )
        self.head = nn.Conv2d(hidden, 2, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, img_t: Tensor, img_s: Tensor, prior: Tensor) -> Tensor:
        from dcpi.geometry import warp

        warped, _ = warp(img_s, prior)
        x = torch.cat([img_t, warped, img_t - warped, prior / self.flow_scale], 1)
        return prior + self.head(self.body(x))


class DISFlowNet(FlowNet):
    """OpenCV DIS optical flow, optionally with a trainable residual refiner.

    Args:
        preset: "ultrafast", "fast" or "medium".
        refine: add the trainable residual CNN (then ``trainable`` is True).
        weights_path: a local checkpoint for the refiner.
        strict_load: True: any missing / unexpected / mismatched key is an error; None (default): a
            warning for a partial load; False: accept a partial load.
        trust_pickled_weights: read a ``weights_path`` file that ``torch.load(weights_only=True)``
            refuses (e.g. an old Lightning checkpoint with pickled hyper-parameters) as a full
            pickle. Unpickling can run code from the file: set it only for files you trust. False
            (default): such a file is an error naming it.
    """

    def __init__(self, preset: str = "medium", refine: bool = False, weights_path: str | None = None,
                 strict_load: bool | None = None, trust_pickled_weights: bool = False) -> None:
        super().__init__(trainable=refine)
        if preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; valid: {list(DIS_PRESETS)}")
        self.preset = preset
        self.refiner = FlowRefiner() if refine else None
        if weights_path is not None:
            if self.refiner is None:
                raise ValueError("weights_path is only meaningful with refine=True (DIS itself has no weights)")
            self.load_report = load_weights(self, weights_path, strict=strict_load, prefixes=("", "refiner."),
                                            what="DISFlowNet", trust_pickled_weights=trust_pickled_weights)
        self._apply_trainable()

    @staticmethod
    def _gray_u8(img: Tensor) -> np.ndarray:
        a = (img.detach().float().clamp(0, 1) * 255.0).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
        return cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY)

    @torch.no_grad()
    def prior(self, img_t: Tensor, img_s: Tensor) -> Tensor:
        """The DIS flow F_{t->s} (B,2,H,W), float32 on the input's device, no gradient."""
        _check_pair(img_t, img_s, type(self).__name__)
        dis = cv2.DISOpticalFlow_create(DIS_PRESETS[self.preset])
        out = []
        for b in range(img_t.shape[0]):
            flow = dis.calc(self._gray_u8(img_t[b]), self._gray_u8(img_s[b]), None)
            out.append(torch.from_numpy(flow).permute(2, 0, 1))
        return torch.stack(out, 0).to(device=img_t.device, dtype=torch.float32)

    def _flow(self, img_t: Tensor, img_s: Tensor) -> Tensor:
        prior = self.prior(img_t, img_s)
        if self.refiner is None:
            return prior
        return self.refiner(img_t.float(), img_s.float(), prior)
