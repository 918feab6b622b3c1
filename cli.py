#!/usr/bin/env python
"""dcpi-depth command line.

LightningCLI subcommands (model and data in subclass mode, any ``class_path``)::

    python cli.py fit      --config configs/synthetic.yaml
    python cli.py validate --config configs/synthetic.yaml --ckpt_path best
    python cli.py test     --config configs/synthetic.yaml --ckpt_path best|last|FILE
    python cli.py predict  --config configs/synthetic.yaml --ckpt_path best [--stack depth.npy]
    python cli.py predict  --config CFG --ckpt_path CKPT --input DIR|IMG|VIDEO [--output OUT]

Extra commands::

    python cli.py check     --config CFG
    python cli.py export    --config CFG --ckpt_path CKPT --output depth.onnx [--dynamic_batch]
    python cli.py export    --config CFG --ckpt_path CKPT --format pt --output weights/
    python cli.py score     --pred depth.npy --gt gt.npz --protocol synthetic --kind depth
    python cli.py export-gt --config configs/synthetic.yaml --out gt.npz
    python cli.py export-gt --data-root KITTI --split-file test_files.txt --out gt_depths.npz

``--ckpt_path best`` / ``last`` outside ``fit`` pick the checkpoint of the newest run of the
config's logger (``<save_dir>/<name>/version_*/checkpoints/``). ``test``/``validate``/
``predict`` with a checkpoint inside a run folder write into that run (``test/``,
``validate/``, ``predict/`` subfolders). Errors of the project's own types end in one line
(``--traceback`` or ``DCPI_DEBUG=1`` for the full trace).
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import io
import logging
import os
import re
import shlex
import shutil
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence

import lightning as L
from jsonargparse import Namespace
from lightning.fabric.plugins.io.checkpoint_io import CheckpointIO
from lightning.pytorch.callbacks import LearningRateMonitor, RichProgressBar
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback
from lightning.pytorch.utilities.exceptions import SIGTERMException

from dcpi.callbacks import DCPICheckpoint, GracefulInterrupt, TrainingInterrupted
from dcpi.module import DCPIDepth


# ------------------------------------------------------------------------------------- errors
class CLIError(Exception):
    """A bad command line or config value; the message names the argument or the file."""


class CheckpointError(CLIError):
    """A checkpoint that cannot be read, written, or does not fit the configured model."""


def _known_errors() -> tuple[type[BaseException], ...]:
    """The project's own error types: reported in one line at the CLI boundary."""
    from dcpi.data.io import DatasetError
    from dcpi.eval.external import EvalInputError
    from dcpi.export import MissingDependency
    from dcpi.predict import MediaError

    return (CLIError, DatasetError, MediaError, EvalInputError, MissingDependency)


def _one_line(exc: BaseException) -> str:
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
    except Exception as e:  # noqa: BLE001 - any reader failure: not a checkpoint
        raise CheckpointError(f"{p} is not a PyTorch checkpoint ({type(e).__name__}: "
                              f"{_one_line(e)[:160]})") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        keys = sorted(ckpt)[:6] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{p} is not a dcpi-depth (Lightning) checkpoint: it has no 'state_dict' "
                              f"(has {keys}); network weights exported with `export --format pt` load "
                              "through the networks' weights_path")
    return ckpt


def _class_of(hp: Any, key: str) -> Optional[str]:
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


def load_weights(model, ckpt_path: Optional[str]) -> None:
    """Load a checkpoint's weights into ``model`` after :func:`check_fits`."""
    if ckpt_path is None:
        return
    ckpt = read_checkpoint(ckpt_path)
    check_fits(model, ckpt, ckpt_path)
    model.load_state_dict(ckpt["state_dict"], strict=True)


_load_weights = load_weights  # the name the tests and benchmarks used


def _ckpt_score(p: Path) -> Optional[float]:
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


def _run_dir_of(ckpt: Path) -> Optional[Path]:
    """The run folder ``<save_dir>/<name>/<version>`` of a checkpoint in its ``checkpoints/``."""
    ckpt = ckpt.resolve()
    if ckpt.parent.name != "checkpoints":
        return None
    run = ckpt.parent.parent
    if any((run / f).exists() for f in ("config.yaml", "hparams.yaml")) or run.name.startswith("version_"):
        return run
    return None


class _GuardedCheckpointIO(CheckpointIO):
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


def _typed_keys(argv: Sequence[str], prefix: str) -> list[str]:
    """Config keys the user typed on the command line under ``prefix`` (``model``, ``trainer``...)."""
    keys = []
    for tok in argv:
        if not tok.startswith("--"):
            continue
        key = tok[2:].split("=", 1)[0].rstrip("+")
        if key == prefix or key.startswith(prefix + "."):
            keys.append(key)
    return keys


def _resolve_key(ns: Namespace, key: str) -> Optional[str]:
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


def _pop_option(argv: list[str], name: str) -> tuple[list[str], Optional[str]]:
    """Remove ``name VALUE`` / ``name=VALUE`` from argv; return (argv, VALUE)."""
    out, value, skip = [], None, False
    for i, tok in enumerate(argv):
        if skip:
            skip = False
            continue
        if tok == name:
            if i + 1 >= len(argv):
                raise CLIError(f"{name} needs a value")
            value, skip = argv[i + 1], True
        elif tok.startswith(name + "="):
            value = tok.split("=", 1)[1]
        else:
            out.append(tok)
    return out, value


def _check_not_file(path: Optional[str], what: str) -> None:
    if path is None:
        return
    p = Path(path)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                raise CLIError(f"{what} {p} is inside or is the file {q}; it must be a folder")
            return


def _check_output_file(path: str, what: str) -> Path:
    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{what} {p} is a folder; give a file name")
    _check_not_file(str(p.parent), f"the folder of {what}")
    return p


# ---------------------------------------------------------------------------------- the CLI
_TEMP_ROOTS: list[str] = []


def _remove_temp_roots() -> None:
    while _TEMP_ROOTS:
        shutil.rmtree(_TEMP_ROOTS.pop(), ignore_errors=True)


def _depth_weights_given(cfg) -> bool:
    """Whether the depth network loads its own weights (e.g. a released model folder)."""
    try:
        return bool(cfg.get("model.init_args.depth_net.init_args.weights_path"))
    except (KeyError, AttributeError):
        return False


class DCPICLI(LightningCLI):
    """LightningCLI with the project's default callbacks and logger, and the checks of the
    command line (``--ckpt_path``, output folders, what would be ignored or pointless)."""

    #: set for the commands that build the objects without a Lightning subcommand (predict on
    #: media, export): configs saved by ``fit`` carry the run-level key ``ckpt_path``
    accept_ckpt_path = False
    #: the command line as given (after our own preprocessing), and options we handle ourselves
    argv: list[str] = []
    stack: Optional[str] = None
    build_as: str = "predict"

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--test_after_fit", type=bool, default=False,
                            help="after `fit`, run `test` on the best checkpoint and print the table")
        if self.accept_ckpt_path:
            parser.add_argument("--ckpt_path", type=Optional[str], default=None,
                                help="checkpoint to load the weights from")
            parser.add_argument("--weights_only", type=Optional[bool], default=None,
                                help="accepted for configs saved by fit; unused here")
        parser.set_defaults({
            "trainer.logger": {
                "class_path": "lightning.pytorch.loggers.TensorBoardLogger",
                "init_args": {"save_dir": "logs", "name": "dcpi"},
            },
        })

    # -------------------------------------------------------------- after parsing, before Lightning
    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        self._ckpt: Optional[dict] = None
        self._typed_model: dict[str, Any] = {}
        sub = self.config.get("subcommand")
        cfg = self.config[sub] if sub else self.config
        stage = sub or self.build_as
        trainer = cfg.get("trainer") or Namespace()
        fast = bool(trainer.get("fast_dev_run"))
        # what the user typed under --model wins over a checkpoint's hyper-parameters (below)
        for key in _typed_keys(self.argv, "model"):
            full = _resolve_key(cfg, key)
            if full is not None:
                self._typed_model[full] = cfg[full]
        self._check_output_dirs(cfg)
        if stage == "fit" and not fast:
            for key in ("max_epochs", "max_steps", "limit_train_batches"):
                if trainer.get(key) == 0:
                    raise CLIError(f"trainer.{key} is 0: nothing would be trained, and the test after fit would score "
                                   f"an untrained network as if it were a result; set trainer.{key} >= 1")
        ckpt_path = cfg.get("ckpt_path")
        if ckpt_path in ("best", "last") and stage != "fit":
            root = self._runs_root(cfg)
            if root is None:
                raise CheckpointError(f"--ckpt_path {ckpt_path} needs a logger with save_dir and name to find the runs; "
                                      "pass a .ckpt file")
            resolved = resolve_run_checkpoint(root, ckpt_path)
            print(f"--ckpt_path {ckpt_path} -> {resolved}", file=sys.stderr)
            ckpt_path = cfg["ckpt_path"] = str(resolved)
        if ckpt_path and ckpt_path not in ("best", "last", "hpc"):
            self._ckpt = read_checkpoint(ckpt_path)
            self._check_hparams_parse(sub, ckpt_path)
            cfg = self.config[sub] if sub else self.config
        else:
            self._typed_model = {}
        if stage == "test" and not ckpt_path and not fast and not _depth_weights_given(cfg):
            raise CLIError("test needs --ckpt_path (a .ckpt file, best or last) or a released model as "
                           "--model.init_args.depth_net.init_args.weights_path DIR: without one it would score an "
                           "untrained network and write its metrics as results")
        if not sub:
            # predict on media and export log nothing: no logger, so no new version folder
            cfg["trainer.logger"] = False
        elif stage in ("test", "validate", "predict") and self._ckpt is not None:
            self._redirect_logs(cfg, Path(ckpt_path), stage)
        if fast:
            # fast_dev_run writes nothing: what would go to the root folder goes to a temporary one
            tmp = tempfile.mkdtemp(prefix="dcpi-fast-dev-run-")
            _TEMP_ROOTS.append(tmp)
            cfg["trainer.default_root_dir"] = tmp

    def _check_output_dirs(self, cfg: Namespace) -> None:
        _check_not_file(cfg.get("trainer.default_root_dir"), "trainer.default_root_dir")
        logger = cfg.get("trainer.logger")
        if isinstance(logger, Namespace) and isinstance(logger.get("init_args"), Namespace):
            save_dir = logger.init_args.get("save_dir")
            _check_not_file(save_dir, "trainer.logger.init_args.save_dir")
            name = logger.init_args.get("name")
            if save_dir and name:
                _check_not_file(str(Path(save_dir) / name), "the run folder <save_dir>/<name>")

    @staticmethod
    def _runs_root(cfg: Namespace) -> Optional[Path]:
        logger = cfg.get("trainer.logger")
        if isinstance(logger, Namespace) and isinstance(logger.get("init_args"), Namespace):
            save_dir, name = logger.init_args.get("save_dir"), logger.init_args.get("name")
            if save_dir:
                return Path(save_dir) / name if name else Path(save_dir)
        return None

    def _check_hparams_parse(self, sub: Optional[str], ckpt_path: str) -> None:
        """The checkpoint's hyper-parameters must parse as the current model's arguments."""
        hp = dict(self._ckpt.get("hyper_parameters") or {})
        hp.pop("_instantiator", None)
        if not hp:
            return
        if "_class_path" in hp:
            import importlib
            import inspect

            cls_path = hp["_class_path"]
            try:
                mod, _, name = cls_path.rpartition(".")
                params = inspect.signature(getattr(importlib.import_module(mod), name).__init__).parameters
            except (ImportError, AttributeError, ValueError) as e:
                raise CheckpointError(f"the model class {cls_path} of {ckpt_path} cannot be imported: {e}") from None
            if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
                unknown = sorted(k for k in hp if k != "_class_path" and k not in params)
                if unknown:
                    raise CheckpointError(f"the hyper-parameters in {ckpt_path} do not fit this version's model "
                                          f"arguments: {name} has no {', '.join(unknown)} (a checkpoint of another "
                                          "version of the code)")
            hp = {"class_path": hp.pop("_class_path"), "dict_kwargs": hp}
        payload = {sub: {"model": hp}} if sub else {"model": hp}
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                merged = self.parser.parse_object(payload, self.config.clone())
        except SystemExit:
            lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
            why = lines[-1].replace("error: ", "") if lines else "parse error"
            raise CheckpointError(f"the hyper-parameters in {ckpt_path} do not fit this version's model arguments: "
                                  f"{why[:300]}") from None
        if not sub:
            # the subcommands get this from Lightning; the build-only commands (predict on media,
            # export) do the same here: the checkpoint's model, then what was typed
            self.config = merged

    def _redirect_logs(self, cfg: Namespace, ckpt: Path, stage: str) -> None:
        run = _run_dir_of(ckpt)
        if run is None or _typed_keys(self.argv, "trainer.logger") or _typed_keys(self.argv, "trainer.default_root_dir"):
            return
        # the run folder spelled as fit spelled it (its ModelCheckpoint state holds that dirpath):
        # Lightning compares the two as strings and warns "dirpath has changed" otherwise
        for state in (self._ckpt.get("callbacks") or {}).values():
            stored = state.get("dirpath") if isinstance(state, dict) else None
            if stored and Path(stored).resolve() == (run / "checkpoints").resolve():
                run = Path(stored).parent
                break
        logger = cfg.get("trainer.logger")
        if not (isinstance(logger, Namespace) and isinstance(logger.get("init_args"), Namespace)):
            return
        cls = str(logger.get("class_path", ""))
        args = logger.init_args
        # another dataset's config on this run's checkpoint (zero-shot Make3D on a KITTI run):
        # its own subfolder, test-make3d/, so that the run's test/ reports stay
        name = args.get("name")
        if name and name != run.parent.name:
            stage = f"{stage}-{name}"
        if cls.endswith("TensorBoardLogger"):
            args["save_dir"], args["name"], args["version"] = str(run.parent.parent), run.parent.name, run.name
            args["sub_dir"] = stage
        elif cls.endswith("CSVLogger"):
            args["save_dir"], args["name"], args["version"] = str(run.parent.parent), run.parent.name, f"{run.name}/{stage}"
        else:
            return
        cfg["trainer.default_root_dir"] = str(run / stage)

    def before_instantiate_classes(self) -> None:
        sub = self.subcommand
        cfg = self.config.get(sub) if sub else self.config
        if self._typed_model:
            changed = []
            for key, value in self._typed_model.items():
                if cfg.get(key) != value:
                    changed.append(f"{key}={value!r} (checkpoint: {cfg.get(key)!r})")
                cfg[key] = value
            if changed:
                print("the command line overrides the checkpoint's hyper-parameters: " + "; ".join(changed),
                      file=sys.stderr)
        # DDP: with BSCA on, the FlowNet is trained, but the CPG warm-up epochs do not run it, so
        # its parameters get no gradient there and DDP must be told (find_unused_parameters).
        # Only the plain string "ddp" is upgraded; an explicit DDPStrategy is left as given.
        trainer, model = cfg.get("trainer"), cfg.get("model")
        if sub != "fit" or trainer is None or model is None or trainer.get("strategy") != "ddp":
            return
        args = model.get("init_args") or {}
        if args.get("bsca", True) and (args.get("cpg_warmup_epochs", 1) > 0
                                       or "flow" not in (args.get("bsca_grad") or [])):
            trainer["strategy"] = "ddp_find_unused_parameters_true"
            from lightning.pytorch.utilities import rank_zero_info

            rank_zero_info("BSCA: the FlowNet gets no gradient in the CPG warm-up epochs (or at all without "
                           "'flow' in bsca_grad), using strategy ddp_find_unused_parameters_true")

    def instantiate_classes(self) -> None:
        super().instantiate_classes()
        strategy = self.trainer.strategy
        strategy.checkpoint_io = _GuardedCheckpointIO(strategy.checkpoint_io)
        if self._ckpt is not None and self.model is not None:
            typed = [f"--{k}" for k in _typed_keys(self.argv, "model")]
            check_fits(self.model, self._ckpt, self._ckpt_path(), typed)

    def _ckpt_path(self) -> Optional[str]:
        sub = self.subcommand
        cfg = self.config.get(sub) if sub else self.config
        return cfg.get("ckpt_path")

    # --------------------------------------------------------------------- subcommand hooks
    def before_fit(self) -> None:
        ckpt = self._ckpt
        if ckpt is not None and "optimizer_states" not in ckpt:
            raise CheckpointError(f"{self._ckpt_path()} holds the weights only (the best checkpoint): it cannot "
                                  "resume training; resume from last.ckpt (--ckpt_path last), or load the weights "
                                  "into a new run through the networks' weights_path")

    def before_predict(self) -> None:
        path = self.stack
        if path is None and not self.trainer.fast_dev_run and self.trainer.log_dir:
            path = str(Path(self.trainer.log_dir) / "depth.npy")
        if path is not None:
            from dcpi.predict import StackWriter

            self.trainer.callbacks.append(StackWriter(path))

    def after_fit(self) -> None:
        interrupt = next((cb for cb in self.trainer.callbacks if isinstance(cb, GracefulInterrupt)), None)
        if interrupt is not None and interrupt.signum is not None:
            # the signal came during the last validation: training ended, the last save point holds it
            last = next((cb.last_path for cb in self.trainer.checkpoint_callbacks
                         if isinstance(cb, DCPICheckpoint) and cb.last_path), None)
            exc = TrainingInterrupted(interrupt.signum, last, self.trainer.global_step, self.trainer.current_epoch)
            exc.log_version = getattr(self.trainer.logger, "version", None)
            raise exc
        if self.config.fit.get("test_after_fit") and not self.trainer.fast_dev_run:
            ckpt = "best" if getattr(self.trainer.checkpoint_callback, "best_model_path", "") else None
            self.trainer.test(self.model, datamodule=self.datamodule, ckpt_path=ckpt)



class _BuildCLI(DCPICLI):
    accept_ckpt_path = True


def _default_callbacks() -> list:
    progress = RichProgressBar(leave=True) if sys.stdout.isatty() else __import__(
        "dcpi.progress", fromlist=["LineProgress"]).LineProgress()
    return [DCPICheckpoint(), LearningRateMonitor(logging_interval="epoch"), GracefulInterrupt(), progress]


def make_cli(args: Optional[Sequence[str]] = None, run: bool = True, build_as: str = "predict") -> DCPICLI:
    cls = DCPICLI if run else _BuildCLI
    argv = list(args) if args is not None else list(sys.argv[1:])
    cls.argv, cls.build_as = argv, build_as
    try:
        return cls(
            model_class=DCPIDepth,
            datamodule_class=L.LightningDataModule,
            subclass_mode_model=True,
            subclass_mode_data=True,
            trainer_defaults={"callbacks": _default_callbacks()},
            save_config_callback=SaveConfigCallback if run else None,
            save_config_kwargs={"overwrite": True},
            args=argv,
            run=run,
        )
    finally:
        if run:  # the run is over (or failed): remove a fast_dev_run's temporary root
            _remove_temp_roots()
            DCPICLI.stack = None


def _build(rest: list[str], build_as: str = "predict") -> DCPICLI:
    """Instantiate model, data and trainer from config arguments without running anything."""
    return make_cli(rest, run=False, build_as=build_as)


def _input_size(dm) -> tuple[int, int]:
    """The network input size a DataModule trains at (its resolved ``_size()`` if it has one)."""
    if hasattr(dm, "_size"):
        h, w = dm._size()
        return int(h), int(w)
    return int(getattr(dm, "height", None) or 192), int(getattr(dm, "width", None) or 640)


def _positive(value: int, name: str) -> int:
    if value < 1:
        raise CLIError(f"{name} must be >= 1, got {value}")
    return value


# ------------------------------------------------------------------------------- commands
def cmd_predict_media(argv: list[str]) -> int:
    own = argparse.ArgumentParser(prog="cli.py predict", add_help=False)
    own.add_argument("--input", required=True)
    own.add_argument("--output", default=None,
                     help="output folder (default: the checkpoint's run folder, predict/<input name>)")
    own.add_argument("--batch_size", type=int, default=8)
    own.add_argument("--no_video", action="store_true", help="do not write an mp4 for a video input")
    ns, rest = own.parse_known_args(argv)
    _positive(ns.batch_size, "--batch_size")
    from dcpi.predict import DepthWriter, MediaDataModule, plan_outputs, resolve_input

    output = ns.output
    if output is None:
        _, ckpt = _pop_option(list(rest), "--ckpt_path")
        run = _run_dir_of(Path(ckpt)) if ckpt and Path(ckpt).is_file() else None
        if run is None:
            raise CLIError("predict --input needs --output (or a --ckpt_path inside a run folder, "
                           "<save_dir>/<name>/version_N/checkpoints/, to write into its predict/ folder)")
        resolve_input(ns.input)
        output = str(run / "predict" / Path(ns.input).stem)
    # everything about the input and the output is checked before the model is built
    plan_outputs(ns.input, output, video=not ns.no_video)
    cli = _build(rest, "predict")
    height, width = _input_size(cli.datamodule)
    dm = MediaDataModule(ns.input, height=height, width=width, batch_size=ns.batch_size)
    load_weights(cli.model, cli.config.get("ckpt_path"))
    writer = DepthWriter(output, video=not ns.no_video)
    cli.trainer.callbacks.append(writer)
    cli.trainer.predict(cli.model, datamodule=dm, return_predictions=False)
    print(f"wrote {writer.count} depth maps to {output}")
    return 0


def cmd_export(argv: list[str]) -> int:
    own = argparse.ArgumentParser(prog="cli.py export", add_help=False)
    own.add_argument("--output", required=True)
    own.add_argument("--format", choices=("onnx", "pt"), default="onnx")
    own.add_argument("--height", type=int, default=None)
    own.add_argument("--width", type=int, default=None)
    own.add_argument("--batch_size", type=int, default=1)
    own.add_argument("--dynamic_batch", action="store_true")
    ns, rest = own.parse_known_args(argv)
    from dcpi.export import export_onnx, export_state_dicts, require

    _positive(ns.batch_size, "--batch_size")
    for name in ("height", "width"):
        v = getattr(ns, name)
        if v is not None and (v < 32 or v % 32):
            raise CLIError(f"--{name} must be a positive multiple of 32, got {v}")
    if ns.format == "onnx":
        require("onnx")  # before anything is built
        _check_output_file(ns.output, "--output")
    else:
        _check_not_file(ns.output, "--output")
    cli = _build(rest, "export")
    load_weights(cli.model, cli.config.get("ckpt_path"))
    if ns.format == "pt":
        paths = export_state_dicts({k: getattr(cli.model, k, None) for k in ("depth_net", "pose_net", "flow_net")},
                                   ns.output)
        for name, path in paths.items():
            print(f"wrote {path} (load with --model.init_args.{name}.init_args.weights_path {path})")
        return 0
    h, w = _input_size(cli.datamodule)
    height, width = ns.height or h, ns.width or w
    path = export_onnx(cli.model.depth_net, ns.output, height, width, ns.batch_size, ns.dynamic_batch)
    print(f"wrote {path} (input image (B,3,{height},{width}), output disparity (B,1,{height},{width}))")
    return 0


class _DataOnlyCLI(_BuildCLI):
    """Parses a config and instantiates only its DataModule (no model, no trainer)."""

    def instantiate_classes(self) -> None:
        from lightning.pytorch.cli import instantiate_class

        data = self.config.get("data")
        if not isinstance(data, Namespace) or not data.get("class_path"):
            raise CLIError("the config has no data section with a class_path")
        self.datamodule = instantiate_class((), data.as_dict())
        self.model = self.trainer = None


def _build_data(rest: list[str], build_as: str):
    _DataOnlyCLI.argv = list(rest)
    _DataOnlyCLI.build_as = build_as
    cli = _DataOnlyCLI(model_class=DCPIDepth, datamodule_class=L.LightningDataModule, subclass_mode_model=True,
                       subclass_mode_data=True, args=list(rest), run=False, save_config_callback=None)
    return cli.datamodule


def cmd_check(argv: list[str]) -> int:
    """``check --config CFG``: read every file a run would read and report every problem."""
    import time

    own = argparse.ArgumentParser(prog="cli.py check", add_help=False)
    own.add_argument("--num_workers", type=int, default=2)
    ns, rest = own.parse_known_args(argv)
    try:
        from dcpi.data.check import check_data
    except ImportError as e:
        raise CLIError(f"the data check is not available in this version (dcpi.data.check: {e})") from e
    dm = _build_data(rest, "check")
    t0 = time.perf_counter()
    problems = check_data(dm, stages=("fit", "test"), num_workers=ns.num_workers)
    dt = time.perf_counter() - t0
    for p in problems:
        print(str(p))
    errors = [p for p in problems if getattr(p, "severity", "error") == "error"]
    if problems:
        print(f"check: {len(errors)} error(s), {len(problems) - len(errors)} warning(s) in {dt:.1f} s",
              file=sys.stderr)
        return 1 if errors else 0
    print(f"check: no problem found ({dt:.1f} s)")
    return 0


def cmd_export_gt_config(argv: list[str]) -> int:
    """``export-gt --config CFG --out gt.npz``: the test set's GT (with its evaluation and dynamic
    masks) in the layout ``score`` reads (key ``data``: one dict per sample)."""
    import numpy as np

    own = argparse.ArgumentParser(prog="cli.py export-gt", add_help=False)
    own.add_argument("--out", required=True)
    ns, rest = own.parse_known_args(argv)
    out = _check_output_file(ns.out, "--out")
    dm = _build_data(rest, "export-gt")
    if hasattr(dm, "prepare_data"):
        dm.prepare_data()
    dm.setup("test")
    ds = getattr(dm, "test_set", None)
    if ds is None:
        raise CLIError(f"{type(dm).__name__} has no test set")
    data = np.empty(len(ds), dtype=object)
    for i in range(len(ds)):
        s = ds[i]
        item = {}
        for key in ("depth_gt", "eval_mask", "dynamic_mask"):
            if key in s:
                v = s[key].numpy() if hasattr(s[key], "numpy") else np.asarray(s[key])
                item[key] = v[0] if v.ndim == 3 and v.shape[0] == 1 else v
        data[i] = item
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, data=data)
    print(f"wrote {out}: {len(ds)} test GT maps (with their masks), in test-set order")
    return 0


# ------------------------------------------------------------------------------- entry point
def _resume_line(argv: Sequence[str], exc: TrainingInterrupted) -> Optional[str]:
    if not exc.checkpoint:
        return None
    args, _ = _pop_option(list(argv), "--ckpt_path")
    args, _ = _pop_option(args, "--trainer.logger.init_args.version")
    args += ["--ckpt_path", exc.checkpoint]
    run = _run_dir_of(Path(exc.checkpoint))
    if run is not None:
        args += ["--trainer.logger.init_args.version", run.name]
    prog = sys.argv[0] if sys.argv and sys.argv[0].endswith("cli.py") else "cli.py"
    return f"python {shlex.quote(prog)} " + shlex.join(args)


def _dispatch(argv: list[str]) -> int:
    cmd = argv[0] if argv else ""
    if cmd == "score":
        from dcpi.eval.score import main as score_main

        _, out_dir = _pop_option(list(argv[1:]), "--out-dir")
        _check_not_file(out_dir, "--out-dir")
        return score_main(argv[1:])
    if cmd == "export-gt":
        if any(a == "--config" or a.startswith("--config=") for a in argv[1:]):
            return cmd_export_gt_config(argv[1:])
        from dcpi.data.kitti import main as kitti_main

        return kitti_main(["export-gt", *argv[1:]])
    if cmd == "export":
        return cmd_export(argv[1:])
    if cmd == "check":
        return cmd_check(argv[1:])
    if cmd == "predict" and any(a == "--input" or a.startswith("--input=") for a in argv[1:]):
        return cmd_predict_media(argv[1:])
    if cmd == "predict":
        argv, stack = _pop_option(argv, "--stack")
        if stack is not None:
            _check_output_file(stack, "--stack")
        DCPICLI.stack = stack
    make_cli(argv)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("DCPI_DEBUG", "").strip() not in ("", "0") or "--traceback" in argv
    argv = join_negative_numbers([a for a in argv if a != "--traceback"])
    quiet_third_party()
    try:
        return _dispatch(argv)
    except TrainingInterrupted as e:
        print(str(e), file=sys.stderr)
        line = _resume_line(argv, e)
        if line:
            print(f"resume with: {line}", file=sys.stderr)
        return 128 + int(e.signum)
    except SIGTERMException:
        print("SIGTERM received before training started: stopped, nothing to resume", file=sys.stderr)
        return 128 + 15
    except _known_errors() as e:
        if debug:
            raise
        print(f"error: {_one_line(e)}  [--traceback or DCPI_DEBUG=1 for the full trace]", file=sys.stderr)
        return 2
    except OSError as e:
        if debug or e.errno != errno.ENOSPC:
            raise
        print(f"error: no space left on device{f' writing {e.filename}' if e.filename else ''}  "
              "[--traceback or DCPI_DEBUG=1 for the full trace]", file=sys.stderr)
        return 2
    finally:
        _remove_temp_roots()


if __name__ == "__main__":
    sys.exit(main())
