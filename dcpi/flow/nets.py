"""The flow networks of supervised flow training: every prediction of an iterative net, the file
of weights the FlowNets load, and a description of a net that rebuilds it from a checkpoint.

:class:`RAFTLevelsFlowNet`
    torchvision's RAFT (raft_small / raft_large, random init) with a correlation pyramid of
    ``corr_levels`` levels, built through torchvision's public constructor (``raft_small(weights=None,
    corr_block=CorrBlock(num_levels=L, radius=r))``). torchvision's builders fix 4 levels, which need
    inputs of at least 128 px (8 * 2**4: the pyramid at 1/8 resolution must keep 2 cells at its
    coarsest level, else torchvision refuses it); with L levels the minimum is 8 * 2**L, 64 px for
    3, so the synthetic set's 64x224 frames run as they are (not upsampled). It is a
    :class:`dcpi.models.FlowNet` (``forward(img_t, img_s) -> F_{t->s}``, ``trainable``, BSCA), so a
    depth config can use it as ``flow_net``; with ``corr_levels=4`` it is ``RAFTFlowNet``'s network
    exactly and their weight files are interchangeable.

The weights file of a flow net (:func:`weights_module`): the state dict of the torchvision RAFT
inside ``RAFTFlowNet`` / ``RAFTLevelsFlowNet`` (their ``weights_path`` loads it into that RAFT),
the whole net otherwise (``DISFlowNet``'s refiner: ``refiner.*`` keys).
"""
from __future__ import annotations

import importlib
import inspect
import logging
from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn
from torch.nn import functional as F

from dcpi.models import DISFlowNet, FlowNet, RAFTFlowNet
from dcpi.models.weights import load_weights

__all__ = ["RAFTLevelsFlowNet", "raft_sequence", "flow_predictions", "weights_module", "flow_net_spec",
           "checkpoint_spec", "build_flow_net"]

log = logging.getLogger("dcpi.flow")


def raft_sequence(model: nn.Module, img_t: Tensor, img_s: Tensor, num_flow_updates: int) -> list[Tensor]:
    """Every prediction of a torchvision RAFT ``model`` on images in [0,1], as ``RAFTFlowNet`` runs
    it: mapped to [-1,1], replicate-padded symmetrically to a multiple of 8, cropped back."""
    h, w = img_t.shape[-2:]
    ph, pw = (-h) % 8, (-w) % 8
    pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)  # left, right, top, bottom

    def prep(x: Tensor) -> Tensor:
        x = x.float() * 2.0 - 1.0
        return F.pad(x, pad, mode="replicate") if (ph or pw) else x

    flows = model(prep(img_t), prep(img_s), num_flow_updates=int(num_flow_updates))
    return [f[:, :, pad[2]:pad[2] + h, pad[0]:pad[0] + w] for f in flows]


class RAFTLevelsFlowNet(FlowNet):
    """torchvision RAFT with ``corr_levels`` correlation levels (see the module docstring).

    Args:
        variant: "raft_small" or "raft_large".
        corr_levels: levels of the correlation pyramid (torchvision's builders: 4); inputs must be at
            least ``8 * 2**corr_levels`` px in H and W.
        corr_radius: lookup radius (None: the variant's, 3 small / 4 large).
        weights_path: a file of this network's weights (torchvision RAFT layout, e.g. written by
            ``FlowTraining.save_flow_weights``).
        num_flow_updates: GRU iterations of ``forward`` (24 = the official RAFT KITTI evaluation).
        input_scale: the images are resized by this factor before RAFT (bilinear) and the flow is
            resized back (bilinear, antialiased) and divided by it: RAFT's 1/8 grid on a 64x224
            frame is 8x28 cells, at 2 it is 16x56 (issue #36's "run it on upsampled inputs"). The
            pixel-centre convention ``u' = (u + 0.5) s - 0.5`` makes the flow scale by exactly s.
        trainable: allow gradients (BSCA; ``FlowTraining`` switches it on).
        freeze_bn: keep BatchNorm layers in eval mode when training (raft_large's context encoder;
            raft_small has none).
        strict_load: True (default): any missing / unexpected / mismatched key is an error.
        trust_pickled_weights: as for ``RAFTFlowNet``.
    """

    def __init__(self, variant: str = "raft_small", corr_levels: int = 3, corr_radius: int | None = None,
                 weights_path: str | None = None, num_flow_updates: int = 24, input_scale: float = 1.0,
                 trainable: bool = False,
                 freeze_bn: bool = True, strict_load: bool | None = True, trust_pickled_weights: bool = False) -> None:
        super().__init__(trainable)
        from torchvision.models import optical_flow as of
        from torchvision.models.optical_flow.raft import CorrBlock

        builders = {"raft_small": (of.raft_small, 3), "raft_large": (of.raft_large, 4)}
        if variant not in builders:
            raise ValueError(f"unknown RAFT variant {variant!r}; valid: {sorted(builders)}")
        if corr_levels < 1:
            raise ValueError(f"corr_levels must be >= 1, got {corr_levels}")
        if num_flow_updates < 1:
            raise ValueError(f"num_flow_updates must be >= 1, got {num_flow_updates}")
        build, default_radius = builders[variant]
        self.variant, self.corr_levels = variant, int(corr_levels)
        self.corr_radius = int(default_radius if corr_radius is None else corr_radius)
        if self.corr_radius < 1:
            raise ValueError(f"corr_radius must be >= 1, got {corr_radius}")
        if not input_scale > 0:
            raise ValueError(f"input_scale must be > 0, got {input_scale}")
        self.num_flow_updates, self.freeze_bn = int(num_flow_updates), bool(freeze_bn)
        self.input_scale = float(input_scale)
        self.min_size = 8 * 2 ** self.corr_levels
        self.model = build(weights=None, progress=False,
                           corr_block=CorrBlock(num_levels=self.corr_levels, radius=self.corr_radius))
        if weights_path is not None:
            self.load_report = load_weights(self.model, weights_path, strict=strict_load, prefixes=("",),
                                            what=f"RAFTLevelsFlowNet({variant}, {self.corr_levels} levels)",
                                            trust_pickled_weights=trust_pickled_weights)
        self._apply_trainable()

    def flow_sequence(self, img_t: Tensor, img_s: Tensor, num_flow_updates: int | None = None) -> list[Tensor]:
        """Every iteration's flow ``F_{t->s}`` (B,2,H,W), first to last (with gradients when they
        are enabled)."""
        h, w = img_t.shape[-2:]
        s = self.input_scale
        hs, ws = (h, w) if s == 1.0 else (round(h * s), round(w * s))
        if hs < self.min_size or ws < self.min_size:
            raise ValueError(f"RAFTLevelsFlowNet with {self.corr_levels} correlation levels needs images of at least "
                             f"{self.min_size}x{self.min_size} px, got {h}x{w}"
                             + (f" (x{s:g} = {hs}x{ws})" if s != 1.0 else ""))
        if s == 1.0:
            return raft_sequence(self.model, img_t, img_s, num_flow_updates or self.num_flow_updates)

        def up(x: Tensor) -> Tensor:
            return F.interpolate(x.float(), size=(hs, ws), mode="bilinear", align_corners=False)

        flows = raft_sequence(self.model, up(img_t), up(img_s), num_flow_updates or self.num_flow_updates)
        scale = flows[0].new_tensor([w / ws, h / hs]).view(1, 2, 1, 1)
        return [F.interpolate(f, size=(h, w), mode="bilinear", align_corners=False, antialias=True) * scale
                for f in flows]

    def _flow(self, img_t: Tensor, img_s: Tensor) -> Tensor:
        return self.flow_sequence(img_t, img_s)[-1]


def _is_torchvision_raft(net: nn.Module) -> bool:
    from torchvision.models.optical_flow import RAFT

    return isinstance(net, RAFT)


def flow_predictions(net: nn.Module, img_t: Tensor, img_s: Tensor, num_flow_updates: int | None = None) -> list[Tensor]:
    """The predictions of ``net`` on images in [0,1], first to last: every RAFT iteration (for
    ``RAFTLevelsFlowNet``, ``RAFTFlowNet`` and a bare torchvision RAFT, ``num_flow_updates`` of them;
    None: the net's own count, 12 for a bare RAFT), else the net's output (a list or tuple of flows is
    taken as a sequence, a tensor as the only prediction)."""
    if isinstance(net, RAFTLevelsFlowNet):
        return net.flow_sequence(img_t, img_s, num_flow_updates)
    if isinstance(net, RAFTFlowNet):
        h, w = img_t.shape[-2:]
        if min(h, w) < 128:
            raise ValueError(f"RAFTFlowNet needs images of at least 128x128 px, got {h}x{w} (dcpi.flow.RAFTLevelsFlowNet "
                             "with corr_levels=3 runs from 64 px)")
        return raft_sequence(net.model, img_t, img_s, num_flow_updates or net.num_flow_updates)
    if _is_torchvision_raft(net):
        return raft_sequence(net, img_t, img_s, num_flow_updates or 12)
    out = net(img_t, img_s)
    return list(out) if isinstance(out, (list, tuple)) else [out]


def weights_module(net: nn.Module) -> nn.Module:
    """The module whose ``state_dict`` is the net's weights file (the module docstring)."""
    if isinstance(net, (RAFTLevelsFlowNet, RAFTFlowNet)):
        return net.model
    return net


def _class_path(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def flow_net_spec(net: nn.Module) -> dict[str, Any] | None:
    """``{"class_path", "init_args"}`` that rebuilds ``net``'s architecture without reading or
    downloading weights (a checkpoint's state dict holds them), for the FlowNets of this project;
    None for any other network."""
    t = type(net)
    if t is RAFTLevelsFlowNet:
        init = {"variant": net.variant, "corr_levels": net.corr_levels, "corr_radius": net.corr_radius,
                "num_flow_updates": net.num_flow_updates, "input_scale": net.input_scale, "freeze_bn": net.freeze_bn}
    elif t is RAFTFlowNet:
        init = {"variant": net.variant, "weights": None, "num_flow_updates": net.num_flow_updates,
                "freeze_bn": net.freeze_bn}
    elif t is DISFlowNet:
        init = {"preset": net.preset, "refine": net.refiner is not None}
    else:
        return None
    return checkpoint_spec({"class_path": _class_path(t), "init_args": init})


def _import(path: str) -> type:
    mod, _, name = path.rpartition(".")
    if not mod:
        raise ValueError(f"flow_net class_path {path!r} is not a dotted path (module.Class)")
    return getattr(importlib.import_module(mod), name)


def checkpoint_spec(spec: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of a ``{"class_path", "init_args"}`` spec with its weight sources switched off (the
    constructor's ``weights`` / ``weights_path`` None, ``pretrained`` False): what a checkpoint
    records, since its state dict holds the weights."""
    if "class_path" not in spec:
        raise ValueError(f"a flow_net config needs a class_path, got keys {sorted(spec)}")
    cls = _import(str(spec["class_path"]))
    init = dict(spec.get("init_args") or {})
    params = inspect.signature(cls.__init__).parameters
    for key, off in (("weights", None), ("weights_path", None), ("pretrained", False)):
        if key in params:
            init[key] = off
    return {"class_path": str(spec["class_path"]), "init_args": init}


def build_flow_net(spec: Mapping[str, Any]) -> nn.Module:
    """Instantiate ``{"class_path", "init_args"}``."""
    if "class_path" not in spec:
        raise ValueError(f"a flow_net config needs a class_path, got keys {sorted(spec)}")
    cls = _import(str(spec["class_path"]))
    net = cls(**dict(spec.get("init_args") or {}))
    if not isinstance(net, nn.Module):
        raise TypeError(f"flow_net {spec['class_path']} is not a torch.nn.Module")
    return net
