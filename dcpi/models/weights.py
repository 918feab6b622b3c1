"""Loading network weights: ImageNet downloads, local checkpoints and released models.

Three ways to initialise a network from outside:

* ``pretrained=True`` downloads the real ImageNet weights through timm or torchvision (e.g.
  ``torchvision.models.ResNet18_Weights.IMAGENET1K_V1`` or timm's ``hrnet_w18.ms_in1k``).  Any
  failure of the download (no network, proxy, missing cache) is turned into a
  :class:`RuntimeError` that says so and points at ``weights_path`` -- see
  :func:`download_or_explain`.
* ``weights_path="file.pth"`` loads one local checkpoint.  The file may hold a plain state dict,
  or a dict with a ``"state_dict"`` / ``"model"`` entry (Lightning checkpoints included);
  ``module.`` prefixes (DataParallel) are removed.  Each key is matched against the network's own
  keys, then against its backbone's (``encoder.`` prefix), so a whole network, an encoder-only
  checkpoint and a bare ImageNet classifier state dict (timm / torchvision / the official
  Lite-Mono ImageNet file) all load.  When nothing matches, a common leading prefix (e.g.
  Lightning's ``depth_net.``) is found and stripped.
* ``weights_path=<release folder>`` (or a list of its files) loads a model in the layout that the
  official DCPI-Depth release, Monodepth2, Lite-Mono and DIFFNet publish: ``encoder.pth`` +
  ``depth.pth`` for a depth network, ``pose_encoder.pth`` + ``pose.pth`` for the PoseNet.  Each
  network translates the release's key names into its own (``_convert_release``); a princeton-vl
  RAFT file is recognised by its keys and translated the same way (see ``flow.py``).  Non-tensor
  entries (``height``, ``width``, ``use_stereo`` in ``encoder.pth``) end up in
  ``LoadReport.info``.

Strictness (``strict_load`` of every network)
    ``True`` raises :class:`StrictLoadError`, listing every missing, unexpected and
    shape-mismatched key, *before* anything is copied into the network.  ``None`` (the default)
    means strict for the release forms (a folder, a list of files, a princeton-vl RAFT file) and
    lenient for a single ordinary file -- but a lenient load that leaves keys of the network
    unloaded emits a :class:`UserWarning` naming them, so a partial load is never silent by
    default.  ``False`` accepts a partial load (the report is logged at INFO level).  Keys that a
    release builds but never uses in its forward pass (Monodepth2's ResNet ``fc``, Lite-Mono's
    CDC-block LayerNorm, DIFFNet's duplicate ``convs.*`` names of its decoder, RAFT's ``norm3``
    aliases) are listed in ``LoadReport.ignored`` with the reason, not as unexpected.

Pickles (``trust_pickled_weights`` of every network)
    Every checkpoint is read with ``torch.load(weights_only=True)``, which rebuilds tensors and
    plain containers and refuses any other pickled object, so nothing in a weights file is
    executed.  A file that it refuses (e.g. an old Lightning ``.ckpt`` whose hyper-parameters are
    pickled objects) is an :class:`UntrustedPickleError` naming the file, the refused global and
    the setting ``trust_pickled_weights``.  Only with ``trust_pickled_weights=True`` -- for a file
    you trust, since unpickling it can run arbitrary code -- is it read as a full pickle
    (``weights_only=False``); this is the only full-pickle load in the project.

Downloads
    :func:`fetch_pretrained` is the single place a download happens (every ``pretrained=True``
    path runs through :func:`download_or_explain`, which calls it); tests patch it.

The :class:`LoadReport` of every load is logged (``logging``, logger ``dcpi.models``), returned,
and stored by the networks as ``net.load_report``.
"""
from __future__ import annotations

import logging
import os
import pickle
import re
import warnings
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar, Union

import torch
from torch import Tensor, nn

__all__ = ["LoadReport", "StrictLoadError", "Conversion", "WeightsPath", "read_state_dict", "read_checkpoint",
           "resolve_weight_files", "load_state_dict_into", "load_checkpoint", "load_weights",
           "download_or_explain", "fetch_pretrained", "UntrustedPickleError"]

log = logging.getLogger("dcpi.models")

T = TypeVar("T")

#: What ``weights_path`` accepts: one file, a release folder, or a list of files.
WeightsPath = Union[str, "os.PathLike[str]", Sequence[str]]


@dataclass
class LoadReport:
    """What a load did. ``matched`` / ``missing`` / ``mismatched`` / ``adapted`` hold the network's
    own key names; ``unexpected`` and ``ignored`` the file's (after key translation)."""

    source: str
    matched: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)
    adapted: list[str] = field(default_factory=list)
    #: file key -> why it is not loaded although it is not an error (unused in the release ...)
    ignored: dict[str, str] = field(default_factory=dict)
    #: non-tensor entries of the files (``height``, ``width``, ``use_stereo`` of encoder.pth)
    info: dict[str, Any] = field(default_factory=dict)
    #: "file" (one ordinary checkpoint) or "release" (a folder / list of files / RAFT release file)
    form: str = "file"
    #: whether the release's key layout was translated
    converted: bool = False
    strict: bool = False
    #: key -> (shape in the file, shape in the network) for ``mismatched``
    shapes: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=dict)
    #: file key -> the file it came from (for messages)
    origin: dict[str, str] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        """True when every key of the network was loaded."""
        return not self.missing and not self.mismatched

    @property
    def clean(self) -> bool:
        """Complete, and nothing in the files was left over."""
        return self.complete and not self.unexpected

    def _where(self, key: str) -> str:
        f = self.origin.get(key)
        return f"{key} (in {os.path.basename(f)})" if f and self.form == "release" else key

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
            + (f", ignored {fmt(list(self.ignored))}" if self.ignored else "")
        )

    __str__ = summary

    def error_message(self, what: str, max_keys: int = 40) -> str:
        """The text of :class:`StrictLoadError`: every problem key, up to ``max_keys`` per kind."""
        lines = [f"strict_load: the weights from {self.source} do not match {what}: "
                 f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, "
                 f"{len(self.mismatched)} shape-mismatched key(s) ({len(self.matched)} matched)."]

        def block(title: str, items: list[str]) -> None:
            if items:
                lines.append(f"{title}:")
                lines.extend(f"  {s}" for s in items[:max_keys])
                if len(items) > max_keys:
                    lines.append(f"  ... (+{len(items) - max_keys} more)")

        block("missing (in the network, not in the files)", self.missing)
        block("unexpected (in the files, not in the network)", [self._where(k) for k in self.unexpected])
        block("shape-mismatched (file vs network)",
              [f"{k}: {tuple(self.shapes[k][0])} vs {tuple(self.shapes[k][1])}" if k in self.shapes else k
               for k in self.mismatched])
        lines.append("Nothing was loaded. Pass strict_load=false to load only the matching keys.")
        return "\n".join(lines)


class StrictLoadError(RuntimeError):
    """Raised by a strict load whose files do not cover the network exactly."""

    def __init__(self, report: LoadReport, what: str) -> None:
        super().__init__(report.error_message(what))
        self.report = report


@dataclass
class Conversion:
    """The result of translating a release's keys into a network's own."""

    state_dict: dict[str, Tensor]
    ignored: dict[str, str] = field(default_factory=dict)
    adapted: list[str] = field(default_factory=list)


class UntrustedPickleError(ValueError):
    """A checkpoint that ``torch.load(weights_only=True)`` refuses, read without
    ``trust_pickled_weights``."""


def _refusal_reason(e: BaseException) -> str:
    """The line of torch's weights_only error that names what was refused (ANSI codes removed)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(e))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    reason = lines[-1] if lines else type(e).__name__
    for ln in lines:
        if ln.startswith("WeightsUnpickler error:"):
            reason = ln[len("WeightsUnpickler error:"):].strip()
            break
    return reason.split(". Please use")[0].rstrip(".")  # torch's advice to allowlist it is not ours


def read_checkpoint(path: str, *, trust_pickled_weights: bool = False) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Read a checkpoint file: ``({name: tensor}, {name: other entry})``.

    The second dict holds the top-level entries that are not tensors (e.g. ``height``, ``width``,
    ``use_stereo`` in a release's encoder.pth).  ``module.`` prefixes are removed.  The file is
    read with ``weights_only=True``; a file that this refuses raises :class:`UntrustedPickleError`
    unless ``trust_pickled_weights`` (then it is unpickled in full, which can run code from it).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weights_path {path!r} does not exist or is not a file")
    try:
        obj: Any = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:  # weights_only refused it (e.g. pickled hyper-parameters)
        reason = _refusal_reason(e)
        if not trust_pickled_weights:
            raise UntrustedPickleError(
                f"{path!r} was refused by torch.load(weights_only=True): {reason}. It holds pickled objects "
                "besides tensors (e.g. an old Lightning checkpoint's hyper-parameters), and unpickling them "
                "can run arbitrary code, so it is not loaded. If you trust the file, set "
                "trust_pickled_weights=true on the network (--model.init_args.<net>.init_args."
                "trust_pickled_weights true), or save its state dict alone (torch.save(sd, 'weights.pth'))."
            ) from e
        log.warning("%s was refused by weights_only=True (%s); trust_pickled_weights is set: loading it as a "
                    "full pickle", path, reason)
        try:
            obj = torch.load(path, map_location="cpu", weights_only=False)  # the documented opt-in
        except Exception as e2:
            raise ValueError(f"{path!r} cannot be read as a PyTorch checkpoint ({type(e2).__name__}: {e2})") from e2
    except Exception as e:  # not a torch file, truncated, ...
        raise ValueError(f"{path!r} cannot be read as a PyTorch checkpoint ({type(e).__name__}: {e})") from e
    for key in ("state_dict", "model", "model_state_dict", "net"):
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path!r} does not contain a state dict (got {type(obj).__name__})")
    out: dict[str, Tensor] = {}
    extras: dict[str, Any] = {}
    for k, v in obj.items():
        k = str(k)
        if not isinstance(v, Tensor):
            if isinstance(v, (int, float, bool, str)) or v is None:
                extras[k] = v
            continue
        while k.startswith("module."):
            k = k[len("module."):]
        out[k] = v
    if not out:
        raise ValueError(f"{path!r} holds no tensors")
    return out, extras


def read_state_dict(path: str, *, trust_pickled_weights: bool = False) -> dict[str, Tensor]:
    """Read a checkpoint file and return a flat ``{name: tensor}`` state dict (see :func:`read_checkpoint`)."""
    return read_checkpoint(path, trust_pickled_weights=trust_pickled_weights)[0]


def resolve_weight_files(weights_path: WeightsPath, release_files: Sequence[str] = ()) -> tuple[list[str], str]:
    """``(files, form)`` for a ``weights_path``: form "release" for a folder (which must hold
    every name in ``release_files``) or a list of files, "file" for a single file."""
    if isinstance(weights_path, (str, os.PathLike)):
        p = os.fspath(weights_path)
        if os.path.isdir(p):
            if not release_files:
                raise ValueError(f"weights_path {p!r} is a folder; this network loads a single checkpoint file")
            files = [os.path.join(p, n) for n in release_files]
            absent = [n for n, f in zip(release_files, files, strict=True) if not os.path.isfile(f)]
            if absent:
                present = sorted(os.listdir(p))
                raise FileNotFoundError(
                    f"release folder {p!r} lacks {', '.join(absent)} (a released model is the files "
                    f"{', '.join(release_files)}); it holds: {', '.join(present[:20]) or 'nothing'}"
                )
            return files, "release"
        if not os.path.isfile(p):
            raise FileNotFoundError(f"weights_path {p!r} does not exist (expected a checkpoint file"
                                    + (f" or a folder with {', '.join(release_files)})" if release_files else ")"))
        return [p], "file"
    if isinstance(weights_path, Sequence):
        files = [os.fspath(f) for f in weights_path]
        if not files:
            raise ValueError("weights_path is an empty list")
        for f in files:
            if not os.path.isfile(f):
                raise FileNotFoundError(f"weights_path entry {f!r} does not exist or is not a file")
        if len(set(map(os.path.abspath, files))) != len(files):
            raise ValueError(f"weights_path lists a file twice: {files}")
        return files, "release"
    raise TypeError(f"weights_path must be a path or a list of paths, got {type(weights_path).__name__}")


def _map_keys(keys: Sequence[str], target: Mapping[str, Any], prefixes: Sequence[str]) -> dict[str, str]:
    mapping: dict[str, str] = {}
    for k in keys:
        for p in prefixes:
            if p + k in target:
                mapping[k] = p + k
                break
    return mapping


def _guess_strip_prefix(keys: Sequence[str], target: Mapping[str, Any], prefixes: Sequence[str]) -> str | None:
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


def _plan(
    module: nn.Module,
    state_dict: Mapping[str, Tensor],
    source: str,
    prefixes: Sequence[str],
    adapt: Callable[[str, Tensor, Tensor], Tensor | None] | None,
) -> tuple[LoadReport, dict[str, Tensor]]:
    """Match ``state_dict`` against ``module``: the report and the tensors to load (nothing loaded)."""
    target = module.state_dict()
    keys = list(state_dict.keys())
    mapping = _map_keys(keys, target, prefixes)
    if not mapping:
        strip = _guess_strip_prefix(keys, target, prefixes)
        if strip is not None:
            log.info("stripping prefix %r from the keys of %s", strip, source)
            state_dict = {k[len(strip):]: v for k, v in state_dict.items() if k.startswith(strip)}
            keys = list(state_dict.keys())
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
                report.shapes[tk] = (tuple(v.shape), tuple(target[tk].shape))
                continue
            v = converted
            report.adapted.append(tk)
        to_load[tk] = v.to(dtype=target[tk].dtype)
        report.matched.append(tk)
    # BatchNorm's step counters are bookkeeping, not weights: not reported as missing.
    report.missing = [k for k in target if k not in to_load and not k.endswith("num_batches_tracked")]
    return report, to_load


def load_state_dict_into(
    module: nn.Module,
    state_dict: Mapping[str, Tensor],
    *,
    source: str = "state dict",
    prefixes: Sequence[str] = ("", "encoder."),
    adapt: Callable[[str, Tensor, Tensor], Tensor | None] | None = None,
) -> LoadReport:
    """Non-strict load of ``state_dict`` into ``module``; returns a :class:`LoadReport`.

    ``adapt(target_key, value, target_value)`` may convert a tensor whose shape differs (e.g. the
    PoseNet's 6-channel ``conv1``); it returns the converted tensor or None.
    """
    report, to_load = _plan(module, state_dict, source, prefixes, adapt)
    module.load_state_dict(to_load, strict=False)
    log.info("%s", report.summary())
    return report


def load_checkpoint(
    module: nn.Module,
    path: str,
    *,
    prefixes: Sequence[str] = ("", "encoder."),
    adapt: Callable[[str, Tensor, Tensor], Tensor | None] | None = None,
    trust_pickled_weights: bool = False,
) -> LoadReport:
    """Non-strict load of the local checkpoint file ``path`` into ``module``."""
    sd = read_state_dict(path, trust_pickled_weights=trust_pickled_weights)
    return load_state_dict_into(module, sd, source=path, prefixes=prefixes, adapt=adapt)


def load_weights(
    module: nn.Module,
    weights_path: WeightsPath,
    *,
    strict: bool | None = None,
    release_files: Sequence[str] = (),
    convert: Callable[[dict[str, Tensor]], Conversion] | None = None,
    is_release_layout: Callable[[dict[str, Tensor]], bool] | None = None,
    layout_is_release_form: bool = False,
    prefixes: Sequence[str] = ("", "encoder."),
    adapt: Callable[[str, Tensor, Tensor], Tensor | None] | None = None,
    what: str | None = None,
    trust_pickled_weights: bool = False,
) -> LoadReport:
    """Load a file, a release folder or a list of files into ``module`` (see the module docstring).

    Args:
        strict: True / False / None (strict for the release forms only; see the module docstring).
        release_files: the file names of a release folder, in the order they are read.
        convert: translates the release's keys into ``module``'s (applied to the release forms and
            to any single file for which ``is_release_layout`` is true).
        layout_is_release_form: a single file in the release's layout counts as a release form
            (strict by default): used for RAFT, whose release is one file.
        prefixes, adapt: as in :func:`load_state_dict_into`.
        what: the network's name in messages.
        trust_pickled_weights: read a file that ``torch.load(weights_only=True)`` refuses as a
            full pickle (which can run code from the file); otherwise it is an
            :class:`UntrustedPickleError`.
    """
    what = what or type(module).__name__
    files, form = resolve_weight_files(weights_path, release_files)
    merged: dict[str, Tensor] = {}
    origin: dict[str, str] = {}
    info: dict[str, Any] = {}
    for f in files:
        sd, extras = read_checkpoint(f, trust_pickled_weights=trust_pickled_weights)
        for k, v in sd.items():
            if k in merged:
                raise ValueError(f"key {k!r} is in both {origin[k]!r} and {f!r}; the files of one model "
                                 "must hold disjoint keys")
            merged[k] = v
            origin[k] = f
        for k, v in extras.items():
            if k in info and info[k] != v:
                log.warning("%s: entry %r is %r here but %r in an earlier file; keeping the first", f, k, v, info[k])
            info.setdefault(k, v)
    converted = False
    ignored: dict[str, str] = {}
    extra_adapted: list[str] = []
    layout = convert is not None and is_release_layout is not None and is_release_layout(merged)
    if convert is not None and (form == "release" or layout):
        conv = convert(merged)
        merged, ignored, extra_adapted = conv.state_dict, conv.ignored, conv.adapted
        converted = True
        if layout and layout_is_release_form:
            form = "release"
    source = files[0] if len(files) == 1 else "[" + ", ".join(files) + "]"
    if len(files) > 1 and len({os.path.dirname(f) for f in files}) == 1:
        source = os.path.join(os.path.dirname(files[0]), "{" + ",".join(os.path.basename(f) for f in files) + "}")
    report, to_load = _plan(module, merged, source, prefixes, adapt)
    report.ignored = ignored
    report.adapted = list(extra_adapted) + [k for k in report.adapted if k not in extra_adapted]
    report.info = info
    report.form = form
    report.converted = converted
    report.origin = origin
    strict_eff = (form == "release") if strict is None else bool(strict)
    report.strict = strict_eff
    if strict_eff and not report.clean:
        raise StrictLoadError(report, what)
    module.load_state_dict(to_load, strict=False)
    log.info("%s", report.summary())
    if not report.complete:
        if strict is None:
            warnings.warn(
                f"{what}: partial load -- {report.summary()}. The keys listed as missing keep their "
                "initial values. Pass strict_load=true to make this an error, or strict_load=false to "
                "accept it without this warning.",
                UserWarning,
                stacklevel=3,
            )
            log.warning("%s: partial load: %s", what, report.summary())
    return report


def fetch_pretrained(fn: Callable[[], T], what: str) -> T:
    """The single place a download happens: runs ``fn`` (a timm / torchvision call that fetches
    the weights of ``what``) and returns its result.  Tests patch it to simulate being offline."""
    return fn()


def download_or_explain(fn: Callable[[], T], what: str) -> T:
    """Run a download ``fn`` through :func:`fetch_pretrained`; on any failure raise a RuntimeError
    that explains the way out."""
    try:
        return fetch_pretrained(fn, what)
    except Exception as e:  # network, DNS, proxy, hub cache ... all mean "could not download"
        raise RuntimeError(
            f"The pretrained weights for {what} could not be downloaded "
            f"({type(e).__name__}: {e}). If this machine is offline, fetch the file elsewhere and "
            f"pass it as weights_path=<local checkpoint>, or set pretrained=False."
        ) from e
