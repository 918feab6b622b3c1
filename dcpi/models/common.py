"""Pieces shared by the depth networks.

* :class:`DepthNet` -- the base class.  ``forward(x)`` takes images (B,3,H,W) in [0,1] (any
  normalisation is done inside each network) and returns ``{s: disp_s}`` for
  ``s = 0 .. num_scales-1``, ``disp_s`` a sigmoid output (B,1,H/2^s,W/2^s).  H and W must be
  multiples of 32 (checked, ValueError naming the value).
* :class:`Conv3x3` / :class:`ConvBlock` -- Monodepth2's decoder layer: reflection padding, 3x3 conv
  (with bias), ELU.

Released models (``weights_path=<folder>``)
    A depth network loads the folder that the official release (and Monodepth2, Lite-Mono,
    DIFFNet) saves: ``encoder.pth`` + ``depth.pth``, or a list of the two files.  The release's
    decoders keep their layers in one ``nn.ModuleList`` called ``decoder`` (keys ``decoder.<i>.``),
    in the order they were created; each network lists its own decoder modules in that order
    (``_release_decoder_order``) and the keys are renamed accordingly.  The ``height`` / ``width``
    stored in encoder.pth become ``release_size``; the first forward pass at another input size
    warns (once per size), since the release resizes its input to that size.
"""
from __future__ import annotations

import logging
import re
import warnings

import torch
from torch import Tensor, nn

from dcpi.geometry import disp_to_depth

from .record import RecordsInit
from .weights import Conversion, LoadReport, WeightsPath, load_weights

log = logging.getLogger("dcpi.models")

_RELEASE_DECODER_KEY = re.compile(r"^(decoder|convs)\.([^.]+)\.(.+)$")

__all__ = ["DepthNet", "Conv3x3", "ConvBlock", "check_input_size", "count_parameters"]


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


class DepthNet(RecordsInit):
    """Base class: an encoder (attribute ``encoder``) and a decoder (attribute ``decoder``). It records
    its constructor arguments (:mod:`dcpi.models.record`), so a checkpoint can rebuild it.

    Subclasses implement ``_forward(x)`` on size-checked [0,1] images, and set ``num_scales``.
    ``load_report`` holds the :class:`LoadReport` of the last ``weights_path`` / pretrained load
    (None when the network is randomly initialised).
    """

    num_scales: int = 4
    input_multiple: int = 32
    #: the files of a release folder
    release_files: tuple[str, ...] = ("encoder.pth", "depth.pth")

    def __init__(self) -> None:
        super().__init__()
        self.load_report: LoadReport | None = None
        #: (height, width) stored in a release's encoder.pth (None when not loaded from one)
        self.release_size: tuple[int, int] | None = None
        self._size_warned: set[tuple[int, int]] = set()

    def forward(self, x: Tensor) -> dict[int, Tensor]:
        check_input_size(x, self.input_multiple, type(self).__name__)
        self.check_release_size(int(x.shape[-2]), int(x.shape[-1]))
        return self._forward(x)

    def check_release_size(self, height: int, width: int) -> bool:
        """False (and a warning, once per size) when ``height x width`` differs from the input
        size stored in the release the weights came from; True otherwise."""
        if self.release_size is None or (height, width) == tuple(self.release_size):
            return True
        if (height, width) not in self._size_warned:
            self._size_warned.add((height, width))
            h, w = self.release_size
            warnings.warn(
                f"{type(self).__name__}: the released weights were trained at {h}x{w} (height/width in "
                f"encoder.pth) but the input is {height}x{width}; the release resizes its input to "
                f"{h}x{w}. Set the data height/width to {h}/{w} to evaluate it as released.",
                UserWarning,
                stacklevel=2,
            )
        return False

    def _forward(self, x: Tensor) -> dict[int, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------------ released models
    def _release_decoder_order(self) -> list[str]:
        """Our decoder's modules (relative to ``decoder.``) in the order of the release's
        ``decoder`` ModuleList."""
        raise NotImplementedError(f"{type(self).__name__} does not know the release's decoder layout")

    def _release_decoder_aliases(self) -> dict[str, int]:
        """Names under which the release registers its decoder modules a second time
        (``convs.<name>``), mapped to their index in the ModuleList."""
        return {}

    def _release_subkey(self, rest: str) -> str:
        """Rename the part of a decoder key below the module (e.g. ``ca.fc.0.weight``)."""
        return rest

    def _release_ignored(self, key: str) -> str | None:
        """Why the release's ``key`` is not loaded (built but unused there), or None."""
        return None

    def _convert_release(self, sd: dict[str, Tensor]) -> Conversion:
        """Translate release keys (encoder.pth + depth.pth merged) into ours. Encoder keys pass
        through (matched with or without the ``encoder.`` prefix); unknown keys pass through and
        end up as unexpected."""
        order = self._release_decoder_order()
        aliases = self._release_decoder_aliases()
        out: dict[str, Tensor] = {}
        ignored: dict[str, str] = {}
        alias_keys: list[tuple[str, str, Tensor]] = []
        for k, v in sd.items():
            why = self._release_ignored(k)
            if why is not None:
                ignored[k] = why
                continue
            m = _RELEASE_DECODER_KEY.match(k)
            if m is not None and m[1] == "decoder" and m[2].isdigit() and int(m[2]) < len(order):
                out[f"decoder.{order[int(m[2])]}.{self._release_subkey(m[3])}"] = v
            elif m is not None and m[1] == "convs" and m[2] in aliases:
                alias_keys.append((k, f"decoder.{aliases[m[2]]}.{m[3]}", v))
            else:
                out[k] = v
        differ: list[str] = []
        for k, canonical, v in alias_keys:
            if canonical in sd:
                ignored[k] = f"the same module as {canonical} (registered twice in the release)"
                if not (sd[canonical].shape == v.shape and torch.equal(sd[canonical], v)):
                    differ.append(k)
            else:
                m = _RELEASE_DECODER_KEY.match(canonical)
                assert m is not None
                out[f"decoder.{order[int(m[2])]}.{self._release_subkey(m[3])}"] = v
        if differ:
            log.warning("%d convs.* entries (e.g. %s) differ from their decoder.* twins although each pair is one "
                        "module in the release; the decoder.* values are loaded (loading into the release's own "
                        "network keeps those too)", len(differ), differ[0])
        return Conversion(out, ignored)

    @staticmethod
    def _is_release_layout(sd: dict[str, Tensor]) -> bool:
        return any((m := _RELEASE_DECODER_KEY.match(k)) is not None and (m[1] == "convs" or m[2].isdigit())
                   for k in sd)

    def _on_release_size(self, height: int, width: int) -> None:
        """Hook: the weights came with a stored input size."""

    def load_weights(self, path: WeightsPath, strict: bool | None = None,
                     trust_pickled_weights: bool = False) -> LoadReport:
        """Load a checkpoint file (whole net, encoder only, or bare backbone), or a release folder
        (``encoder.pth`` + ``depth.pth``) / a list of its files; see :mod:`dcpi.models.weights`
        (``trust_pickled_weights``: read a file that weights_only=True refuses as a full pickle)."""
        report = load_weights(
            self, path, strict=strict, release_files=self.release_files, convert=self._convert_release,
            is_release_layout=self._is_release_layout, prefixes=("", "encoder."), what=type(self).__name__,
            trust_pickled_weights=trust_pickled_weights,
        )
        self.load_report = report
        h, w = report.info.get("height"), report.info.get("width")
        if isinstance(h, int) and isinstance(w, int) and not isinstance(h, bool):
            self.release_size = (h, w)
            self._size_warned.clear()
            self._on_release_size(h, w)
        return report

    @torch.no_grad()
    def predict_depth(self, x: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> Tensor:
        """Convenience: full-resolution depth (B,1,H,W) via :func:`disp_to_depth`."""
        return disp_to_depth(self(x)[0], min_depth, max_depth)[1]
