"""Helpers of the command line (``dcpi.cli``): the project's error types and their one-line
messages, the third-party notices filtered by default, checkpoint files (reading, checking that
they fit, finding ``best``/``last`` of a run, atomic writing) and argv preprocessing."""
from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jsonargparse import ArgumentParser, Namespace
from lightning.fabric.plugins.io.checkpoint_io import CheckpointIO
from lightning.pytorch.cli import LightningArgumentParser


# ------------------------------------------------------------------------------------- errors
class CLIError(Exception):
    """A bad command line or config value; the message names the argument or the file."""


class CheckpointError(CLIError):
    """A checkpoint that cannot be read, written, or does not fit the configured model."""


def known_errors() -> tuple[type[BaseException], ...]:
    """The project's own error types: reported in one line at the CLI boundary."""
    from dcpi.data.io import DatasetError
    from dcpi.eval.external import EvalInputError
    from dcpi.export import MissingDependency
    from dcpi.predict import MediaError

    return (CLIError, DatasetError, MediaError, EvalInputError, MissingDependency)


def original_error(exc: BaseException) -> BaseException:
    """The exception that started ``exc``: the first one in its chain of causes that was raised
    outside jsonargparse. jsonargparse wraps an error of a constructor (a download that failed, a
    value out of range) in a ValueError per nesting level, the outer one a "Does not validate
    against any of the Union subtypes" dump of the whole config; the user needs the inner one."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        tb, last = e.__traceback__, None
        while tb is not None:
            last, tb = tb, tb.tb_next
        where = Path(last.tb_frame.f_code.co_filename).parts if last is not None else ()
        if "jsonargparse" not in where:
            return e
        e = e.__cause__ or e.__context__
    return exc


def is_depth_model(model_cfg: Any) -> bool:
    """Whether a config's ``model`` entry (``class_path``/``init_args``) builds a DCPIDepth or a
    subclass (the CLI also trains other modules, e.g. ``dcpi.flow.FlowTraining``)."""
    import importlib

    from dcpi.module import DCPIDepth

    path = str(model_cfg.get("class_path", "")) if hasattr(model_cfg, "get") else ""
    mod, _, name = path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError, ValueError):
        return False
    return isinstance(cls, type) and issubclass(cls, DCPIDepth)


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` without a DataLoader worker's embedded traceback."""
    msg = str(exc).strip()
    if "Original Traceback" in msg:  # re-raised from a DataLoader worker
        last = [ln for ln in msg.splitlines() if ln.strip()][-1].strip()
        msg = re.sub(r"^[\w.]+(Error|Exception): ", "", last)
    return " ".join(msg.split())


# --------------------------------------------------------------------------- quiet by default
_THIRD_PARTY_WARNINGS = (
    # torch 2.14 deprecates pytree's LeafSpec, which Lightning 2.6 still calls in every step
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning),
    # we pass LightningCLI an explicit argv (after our own preprocessing) from the shell too
    (r"LightningCLI's args parameter is intended to run from within Python", UserWarning),
    # torch.onnx's notes on the legacy exporter and the tracer (see dcpi.export)
    (r".*legacy TorchScript-based ONNX export", DeprecationWarning),
)


class _DropTips(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "litlogger" not in record.getMessage()


def quiet_third_party() -> None:
    """Filter the known third-party notices (only those; the project's own warnings stay)."""
    for message, category in _THIRD_PARTY_WARNINGS:
        warnings.filterwarnings("ignore", message=message, category=category)
    logger = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if not any(isinstance(f, _DropTips) for f in logger.filters):
        logger.addFilter(_DropTips())  # Lightning's "Tip: ... litlogger" advertisement


# ---------------------------------------------------------------------------- checkpoint files
def read_checkpoint(path: str | Path) -> dict:
    """Load a Lightning checkpoint lazily (memory-mapped); CheckpointError names the file."""
    import torch

    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint {p} does not exist")
    if p.is_dir():
        raise CheckpointError(f"checkpoint {p} is a folder; pass a .ckpt file (or best / last)")
    try:
        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError:  # an old, non-zip torch file cannot be memory-mapped
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # any reader failure: not a checkpoint
        raise CheckpointError(f"{p} is not a PyTorch checkpoint ({type(e).__name__}: "
                              f"{one_line(e)[:160]})") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        keys = sorted(ckpt)[:6] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{p} is not a dcpi-depth (Lightning) checkpoint: it has no 'state_dict' "
                              f"(has {keys}); network weights exported with `export --format pt` load "
                              "through the networks' weights_path")
    return ckpt


def _class_of(hp: Any, key: str) -> str | None:
    v = hp.get(key) if isinstance(hp, dict) else None
    if isinstance(v, dict):
        return v.get("class_path")
    return getattr(v, "class_path", None) if v is not None else None


def check_fits(model, ckpt: dict, path: str | Path, typed: Sequence[str] = ()) -> None:
    """Raise CheckpointError when the checkpoint's weights do not fit ``model`` (names, shapes)."""
    own = model.state_dict()
    state = ckpt["state_dict"]
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shape = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if not (missing or unexpected or shape):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} weights missing (e.g. {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
    if shape:
        k = shape[0]
        parts.append(f"{len(shape)} of another shape (e.g. {k}: {tuple(state[k].shape)} in the checkpoint, "
                     f"{tuple(own[k].shape)} in the model)")
    hp = ckpt.get("hyper_parameters") or {}
    nets = []
    for key in ("depth_net", "pose_net", "flow_net"):
        theirs, ours = _class_of(hp, key), type(getattr(model, key, None)).__name__
        if theirs and theirs.rsplit(".", 1)[-1] != ours:
            nets.append(f"{key}: {theirs.rsplit('.', 1)[-1]} in the checkpoint, {ours} configured")
    msg = f"checkpoint {path} does not fit the configured model: " + "; ".join(parts)
    if nets:
        msg += " [" + "; ".join(nets) + "]"
    if typed:
        msg += f" (set on the command line: {', '.join(typed)})"
    raise CheckpointError(msg)


def load_weights(model, ckpt_path: str | None) -> None:
    """Load a checkpoint's weights into ``model`` after :func:`check_fits`."""
    if ckpt_path is None:
        return
    ckpt = read_checkpoint(ckpt_path)
    check_fits(model, ckpt, ckpt_path)
    model.load_state_dict(ckpt["state_dict"], strict=True)



def _ckpt_score(p: Path) -> float | None:
    m = re.search(r"(?:absrel|photo)(-?[0-9.]+?)(?:-v\d+)?\.ckpt$", p.name)
    return float(m.group(1)) if m else None


def resolve_run_checkpoint(root: Path, which: str) -> Path:
    """``best`` / ``last`` of the newest run under ``root`` (= ``<save_dir>/<name>``)."""
    runs = sorted(d for d in root.glob("*/checkpoints") if d.is_dir()) if root.is_dir() else []
    found = []
    for ck in runs:
        files = [f for f in ck.glob("*.ckpt") if f.is_file()]
        lasts = [f for f in files if f.name.startswith("last")]
        pick = lasts if which == "last" else [f for f in files if f not in lasts]
        if not pick:
            continue
        if which == "best" and all(_ckpt_score(f) is not None for f in pick):
            best = min(pick, key=_ckpt_score)
        else:
            best = max(pick, key=lambda f: f.stat().st_mtime)
        found.append(best)
    if not found:
        raise CheckpointError(f"--ckpt_path {which}: no {which} checkpoint under {root}/*/checkpoints/ "
                              f"(train first, or pass a .ckpt file)")
    return max(found, key=lambda f: f.stat().st_mtime)


def run_dir_of(ckpt: Path) -> Path | None:
    """The run folder ``<save_dir>/<name>/<version>`` of a checkpoint in its ``checkpoints/``."""
    ckpt = ckpt.resolve()
    if ckpt.parent.name != "checkpoints":
        return None
    run = ckpt.parent.parent
    if any((run / f).exists() for f in ("config.yaml", "hparams.yaml")) or run.name.startswith("version_"):
        return run
    return None


class GuardedCheckpointIO(CheckpointIO):
    """Wraps the strategy's CheckpointIO: a local checkpoint is written to ``<path>.partial`` in
    its own folder and then renamed over ``<path>`` (atomic on one file system), so a failed write
    (a full disk, permissions) leaves no truncated ``.ckpt`` and any previous file at that path
    as it was; the failure becomes a CheckpointError naming the file. (Lightning's own write goes
    through a temporary file in the system temp folder, whose final move to another device can
    leave a truncated file.)"""

    def __init__(self, inner: CheckpointIO) -> None:
        self.inner = inner

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        local = "://" not in str(path)
        target = Path(path)
        partial = target.with_name(target.name + ".partial") if local else None
        try:
            if local:
                self.inner.save_checkpoint(checkpoint, partial, storage_options=storage_options)
                os.replace(partial, target)
            else:
                self.inner.save_checkpoint(checkpoint, path, storage_options=storage_options)
        except OSError as e:
            if partial is not None:
                with contextlib.suppress(OSError):
                    partial.unlink()
            why = "no space left on device" if e.errno == errno.ENOSPC else (e.strerror or str(e))
            raise CheckpointError(f"cannot write the checkpoint {path}: {why} (nothing was written there; a previous "
                                  "file at that path is unchanged; free space or point the logger's save_dir "
                                  "elsewhere)") from e

    def load_checkpoint(self, path, map_location=None, **kwargs):
        return self.inner.load_checkpoint(path, map_location=map_location, **kwargs)

    def remove_checkpoint(self, path) -> None:
        self.inner.remove_checkpoint(path)

    def teardown(self) -> None:
        self.inner.teardown()


# ------------------------------------------------------------------------------------ --help
def class_arguments_help(cls: type, key: str) -> str:
    """The help of ``cls``'s init arguments under ``--key.*`` (jsonargparse's ``--key.help CLASS``
    text without its usage block): every argument with its type, default and, for ``Literal`` and
    ``bool`` arguments, the valid values."""
    sub = ArgumentParser(add_help=False)
    sub.add_class_arguments(cls, key)
    text = sub.format_help()
    _, sep, groups = text.partition("\n\n")  # the usage block ends at the first blank line
    return groups if sep else text


class HelpParser(LightningArgumentParser):
    """LightningCLI's parser, whose ``--help`` ends with the init arguments of the default classes
    of subclass-mode keys (``help_classes``: key -> class). In subclass mode ``fit --help`` shows
    ``--model`` as one ``CONFIG | CLASS_PATH_OR_NAME`` option; the text added here lists the
    default model's arguments, their ``Literal`` choices and the networks' known subclasses, as
    ``--model.help CLASS`` does, without changing what is parsed."""

    help_classes: dict[str, type] = {}

    def format_help(self, *args, **kwargs) -> str:
        text = super().format_help(*args, **kwargs)
        for key, cls in self.help_classes.items():
            name = f"{cls.__module__}.{cls.__qualname__}"
            text += (f"\nArguments of the default --{key} class, {name} (as --{key}.init_args.NAME or "
                     f"--{key}.NAME; --{key}.help CLASS for another class):\n\n"
                     + class_arguments_help(cls, key))
        return text


# ------------------------------------------------------------------------------ argv helpers
_NEGATIVE = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


def join_negative_numbers(argv: Sequence[str]) -> list[str]:
    """``--key -1e-3`` -> ``--key=-1e-3``: argparse takes a negative number in exponent form
    (or ``-inf``) after a space for an option and stops with "expected one argument"."""
    out: list[str] = []
    for tok in argv:
        if out and _NEGATIVE.match(tok) and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out


def typed_keys(argv: Sequence[str], prefix: str) -> list[str]:
    """Config keys the user typed on the command line under ``prefix`` (``model``, ``trainer``...)."""
    keys = []
    for tok in argv:
        if not tok.startswith("--"):
            continue
        key = tok[2:].split("=", 1)[0].rstrip("+")
        if key == prefix or key.startswith(prefix + "."):
            keys.append(key)
    return keys


def resolve_key(ns: Namespace, key: str) -> str | None:
    """``model.depth_net`` -> ``model.init_args.depth_net`` (subclass-mode shorthand)."""
    cur: Any = ns
    out: list[str] = []
    for part in key.split("."):
        if isinstance(cur, Namespace) and part in cur:
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, Namespace) and isinstance(cur.get("init_args"), Namespace) and part in cur["init_args"]:
            out += ["init_args", part]
            cur = cur["init_args"][part]
        else:
            return None
    return ".".join(out)


def check_not_file(path: str | None, what: str) -> None:
    if path is None:
        return
    p = Path(path)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                raise CLIError(f"{what} {p} is inside or is the file {q}; it must be a folder")
            return


def check_output_file(path: str, what: str) -> Path:
    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{what} {p} is a folder; give a file name")
    check_not_file(str(p.parent), f"the folder of {what}")
    return p


# ----------------------------------------------------------------------------- config files
def _config_args(argv: Sequence[str]) -> list[str]:
    out, it = [], iter(argv)
    for a in it:
        if a == "--config":
            v = next(it, None)
            if v is not None:
                out.append(v)
        elif a.startswith("--config="):
            out.append(a.split("=", 1)[1])
    return out


def _yaml_problem(path: Path, seen: set[Path]) -> str | None:
    """A syntax error in the YAML file ``path`` or in a config file it names (jsonargparse reads
    those relative to the naming file's folder), as a sentence naming the file and the line."""
    import yaml

    path = path.resolve()
    if path in seen:
        return None
    seen.add(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None  # jsonargparse reports a missing or unreadable file with its name
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = getattr(e, "problem", None) or str(e).splitlines()[0]
        return f"config file {path}{where}: not valid YAML ({what})"

    def nested(value: Any):
        if isinstance(value, dict):
            for v in value.values():
                yield from nested(v)
        elif isinstance(value, list):
            for v in value:
                yield from nested(v)
        elif isinstance(value, str) and value.endswith((".yaml", ".yml")):
            yield value

    for ref in nested(data):
        child = path.parent / ref
        if child.is_file():
            problem = _yaml_problem(child, seen)
            if problem:
                return problem
    return None


def check_config_files(argv: Sequence[str]) -> None:
    """Raise :class:`CLIError` naming the file and line when a ``--config`` file (or a config file
    it includes) is not valid YAML; jsonargparse's own message names neither when several files
    are given ("in '<unicode string>', line 3")."""
    seen: set[Path] = set()
    for name in _config_args(argv):
        problem = _yaml_problem(Path(name), seen)
        if problem:
            raise CLIError(problem)
