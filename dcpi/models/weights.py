"""Loading network weights: ImageNet downloads and local checkpoints.

Two ways to initialise a backbone from outside:

* ``pretrained=True`` downloads the real ImageNet weights through timm or torchvision (e.g.
  ``torchvision.models.ResNet18_Weights.IMAGENET1K_V1`` or timm's ``hrnet_w18.ms_in1k``).  Any
  failure of the download (no network, proxy, missing cache) is turned into a
  :class:`RuntimeError` that says so and points at ``weights_path`` -- see
  :func:`download_or_explain`.
* ``weights_path="file.pth"`` loads a local checkpoint with :func:`load_checkpoint`.  The file may
  hold a plain state dict, or a dict with a ``"state_dict"`` / ``"model"`` entry (Lightning
  checkpoints included); ``module.`` prefixes (DataParallel) are removed.  Each key is matched
  against the network's own keys, then against its backbone's (``encoder.`` prefix), so a whole
  DepthNet checkpoint, an encoder-only checkpoint (Monodepth2's ``encoder.pth``) and a bare
  ImageNet classifier state dict (timm / torchvision / the official Lite-Mono ImageNet file) all
  load.  When nothing matches, a common leading prefix (e.g. Lightning's ``depth_net.``) is found
  and stripped.  Loading is never strict: a :class:`LoadReport` lists what matched, what the
  network still misses, what the file had in excess and what had the wrong shape.  The report is
  logged (``logging``, logger ``dcpi.models``), returned, and stored by the networks as
  ``net.load_report``.
"""
from __future__ import annotations

import logging
import os
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence, TypeVar

import torch
from torch import Tensor, nn

__all__ = ["LoadReport", "read_state_dict", "load_state_dict_into", "load_checkpoint", "download_or_explain"]

log = logging.getLogger("dcpi.models")

T = TypeVar("T")


@dataclass
class LoadReport:
    """What a non-strict load did. Keys are the network's own (after prefix mapping)."""

    source: str
    matched: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)
    adapted: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """True when every key of the network was loaded."""
        return not self.missing and not self.mismatched

    def summary(self, max_keys: int = 8) -> str:
        def fmt(keys: list[str]) -> str:
            shown = ", ".join(keys[:max_keys])
            more = f", ... (+{len(keys) - max_keys})" if len(keys) > max_keys else ""
            return f"{len(keys)}" + (f" [{shown}{more}]" if keys else "")

        return (
            f"weights from {self.source}: matched {len(self.matched)}, "
            f"missing {fmt(self.missing)}, unexpected {fmt(self.unexpected)}, "
            f"shape-mismatched {fmt(self.mismatched)}"
            + (f", adapted {fmt(self.adapted)}" if self.adapted else "")
        )

    __str__ = summary


def read_state_dict(path: str) -> dict[str, Tensor]:
    """Read a checkpoint file and return a flat ``{name: tensor}`` state dict."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weights_path {path!r} does not exist or is not a file")
    try:
        obj: Any = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # e.g. a Lightning checkpoint with pickled hyper-parameters
        log.warning("%s cannot be read with weights_only=True; loading it as a full pickle", path)
        obj = torch.load(path, map_location="cpu", weights_only=False)
    for key in ("state_dict", "model", "model_state_dict", "net"):
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path!r} does not contain a state dict (got {type(obj).__name__})")
    out: dict[str, Tensor] = {}
    for k, v in obj.items():
        if not isinstance(v, Tensor):
            continue
        k = str(k)
        while k.startswith("module."):
            k = k[len("module."):]
        out[k] = v
    if not out:
        raise ValueError(f"{path!r} holds no tensors")
    return out


def _map_keys(keys: Sequence[str], target: Mapping[str, Any], prefixes: Sequence[str]) -> dict[str, str]:
    mapping: dict[str, str] = {}
    for k in keys:
        for p in prefixes:
            if p + k in target:
                mapping[k] = p + k
                break
    return mapping


def _guess_strip_prefix(keys: Sequence[str], target: Mapping[str, Any], prefixes: Sequence[str]) -> Optional[str]:
    """Most common leading dotted prefix whose removal makes keys match the target."""
    votes: Counter[str] = Counter()
    for k in keys:
        parts = k.split(".")
        for i in range(1, len(parts)):
            rest = ".".join(parts[i:])
            if any(p + rest in target for p in prefixes):
                votes[".".join(parts[:i]) + "."] += 1
                break
    return votes.most_common(1)[0][0] if votes else None


def load_state_dict_into(
    module: nn.Module,
    state_dict: Mapping[str, Tensor],
    *,
    source: str = "state dict",
    prefixes: Sequence[str] = ("", "encoder."),
    adapt: Optional[Callable[[str, Tensor, Tensor], Optional[Tensor]]] = None,
) -> LoadReport:
    """Non-strict load of ``state_dict`` into ``module``; returns a :class:`LoadReport`.

    ``adapt(target_key, value, target_value)`` may convert a tensor whose shape differs (e.g. the
    PoseNet's 6-channel ``conv1``); it returns the converted tensor or None.
    """
    target = module.state_dict()
    keys = list(state_dict.keys())
    mapping = _map_keys(keys, target, prefixes)
    if not mapping:
        strip = _guess_strip_prefix(keys, target, prefixes)
        if strip is not None:
            stripped = {k[len(strip):]: v for k, v in state_dict.items() if k.startswith(strip)}
            log.info("stripping prefix %r from the keys of %s", strip, source)
            state_dict = stripped
            keys = list(stripped.keys())
            mapping = _map_keys(keys, target, prefixes)

    report = LoadReport(source=source)
    to_load: dict[str, Tensor] = {}
    for k in keys:
        if k not in mapping:
            report.unexpected.append(k)
            continue
        tk = mapping[k]
        v = state_dict[k]
        if v.shape != target[tk].shape:
            converted = adapt(tk, v, target[tk]) if adapt is not None else None
            if converted is None or converted.shape != target[tk].shape:
                report.mismatched.append(tk)
                continue
            v = converted
            report.adapted.append(tk)
        to_load[tk] = v.to(dtype=target[tk].dtype)
        report.matched.append(tk)
    module.load_state_dict(to_load, strict=False)
    # BatchNorm's step counters are bookkeeping, not weights: not reported as missing.
    report.missing = [k for k in target if k not in to_load and not k.endswith("num_batches_tracked")]
    log.info("%s", report.summary())
    return report


def load_checkpoint(
    module: nn.Module,
    path: str,
    *,
    prefixes: Sequence[str] = ("", "encoder."),
    adapt: Optional[Callable[[str, Tensor, Tensor], Optional[Tensor]]] = None,
) -> LoadReport:
    """Load the local checkpoint ``path`` into ``module`` (see the module docstring)."""
    sd = read_state_dict(path)
    return load_state_dict_into(module, sd, source=path, prefixes=prefixes, adapt=adapt)


def download_or_explain(fn: Callable[[], T], what: str) -> T:
    """Run a download ``fn``; on any failure raise a RuntimeError that explains the way out."""
    try:
        return fn()
    except Exception as e:  # network, DNS, proxy, hub cache ... all mean "could not download"
        raise RuntimeError(
            f"The pretrained weights for {what} could not be downloaded "
            f"({type(e).__name__}: {e}). If this machine is offline, fetch the file elsewhere and "
            f"pass it as weights_path=<local checkpoint>, or set pretrained=False."
        ) from e
