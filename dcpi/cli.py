"""dcpi-depth command line: ``dcpi`` (console script) or ``python cli.py`` (a shim in the repository).

LightningCLI subcommands (model and data in subclass mode, any ``class_path``)::

    dcpi fit      --config configs/synthetic.yaml
    dcpi validate --config configs/synthetic.yaml --ckpt_path best
    dcpi test     --config configs/synthetic.yaml --ckpt_path best|last|FILE
    dcpi predict  --config configs/synthetic.yaml --ckpt_path best [--stack depth.npy]
    dcpi predict  --config CFG --ckpt_path CKPT --input DIR|IMG|VIDEO [--output OUT]

Extra commands::

    dcpi check     --config CFG
    dcpi export    --config CFG --ckpt_path CKPT --output depth.onnx [--dynamic_batch]
    dcpi export    --config CFG --ckpt_path CKPT --format pt --output weights/
    dcpi score     --pred depth.npy --gt gt.npz --protocol synthetic --kind depth
    dcpi export-gt --config configs/synthetic.yaml --out gt.npz
    dcpi export-gt --data-root KITTI --split-file test_files.txt --out gt_depths.npz

``--ckpt_path best`` / ``last`` outside ``fit`` pick the checkpoint of the newest run of the
config's logger (``<save_dir>/<name>/version_*/checkpoints/``). ``test``/``validate``/
``predict`` with a checkpoint inside a run folder write into that run (``test/``,
``validate/``, ``predict/`` subfolders). Errors of the project's own types end in one line
(``--traceback`` or ``DCPI_DEBUG=1`` for the full trace).
"""
from __future__ import annotations

import contextlib
import errno
import io
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
from jsonargparse import Namespace
from lightning.pytorch.callbacks import LearningRateMonitor, RichProgressBar
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback
from lightning.pytorch.utilities.exceptions import SIGTERMException

from dcpi.callbacks import DCPICheckpoint, DiscardEmptyRun, GracefulInterrupt, TrainingInterrupted
from dcpi.clitools import (  # noqa: F401 - re-exported: the names the tests and benchmarks use
    CheckpointError,
    CLIError,
    HelpParser,
    _check_not_file,
    _check_output_file,
    _GuardedCheckpointIO,
    _known_errors,
    _load_weights,
    _one_line,
    _pop_option,
    _resolve_key,
    _run_dir_of,
    _typed_keys,
    check_config_files,
    check_fits,
    is_depth_model,
    join_negative_numbers,
    load_weights,
    original_error,
    quiet_third_party,
    read_checkpoint,
    resolve_run_checkpoint,
)
from dcpi.data.paths import data_path_problems
from dcpi.module import DCPIDepth
from dcpi.runtime import apply_from_env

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
    stack: str | None = None
    build_as: str = "predict"

    def add_arguments_to_parser(self, parser) -> None:
        if isinstance(parser, HelpParser):
            parser.help_classes = {"model": DCPIDepth}  # --help lists DCPIDepth's arguments
        parser.add_argument("--test_after_fit", type=bool, default=False,
                            help="after `fit`, run `test` on the best checkpoint and print the table")
        if self.accept_ckpt_path:
            parser.add_argument("--ckpt_path", type=str | None, default=None,
                                help="checkpoint to load the weights from")
            parser.add_argument("--weights_only", type=bool | None, default=None,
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
        self._ckpt: dict | None = None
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
    def _runs_root(cfg: Namespace) -> Path | None:
        logger = cfg.get("trainer.logger")
        if isinstance(logger, Namespace) and isinstance(logger.get("init_args"), Namespace):
            save_dir, name = logger.init_args.get("save_dir"), logger.init_args.get("name")
            if save_dir:
                return Path(save_dir) / name if name else Path(save_dir)
        return None

    def _check_hparams_parse(self, sub: str | None, ckpt_path: str) -> None:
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
                model_cls = getattr(importlib.import_module(mod), name)
                params = inspect.signature(model_cls.__init__).parameters
            except (ImportError, AttributeError, ValueError) as e:
                raise CheckpointError(f"the model class {cls_path} of {ckpt_path} cannot be imported: {e}") from None
            # DCPIDepth's **legacy takes the flat arguments of earlier versions, and only those
            legacy = getattr(model_cls, "legacy_arguments", None)
            known = set(params) | (set(legacy()) if legacy else set())
            if legacy or not any(p.kind is p.VAR_KEYWORD for p in params.values()):
                unknown = sorted(k for k in hp if k != "_class_path" and k not in known)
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
        if sub != "fit" or trainer is None or model is None or trainer.get("strategy") != "ddp" \
                or not is_depth_model(model):
            return
        args = model.get("init_args") or {}
        loss, schedule = args.get("loss") or {}, args.get("schedule") or {}
        if loss.get("bsca", True) and (schedule.get("cpg_warmup_epochs", 1) > 0
                                       or "flow" not in (loss.get("bsca_grad") or [])):
            trainer["strategy"] = "ddp_find_unused_parameters_true"
            from lightning.pytorch.utilities import rank_zero_info

            rank_zero_info("BSCA: the FlowNet gets no gradient in the CPG warm-up epochs (or at all without "
                           "'flow' in bsca_grad), using strategy ddp_find_unused_parameters_true")

    def instantiate_classes(self) -> None:
        sub = self.subcommand
        cfg = self.config.get(sub) if sub else self.config
        # the data paths first, before any network is built (or downloaded); a run that lacks both
        # the data and the weights says both at once
        problems = data_path_problems(cfg.get("data")) if sub else []
        try:
            super().instantiate_classes()
        except Exception as e:  # noqa: BLE001 - reported as one line, the cause kept for --traceback
            cause = original_error(e)
            why = str(cause) if isinstance(cause, _known_errors()) else f"{type(cause).__name__}: {cause}"
            problems.append(f"cannot build the model and data: {why}")
            raise CLIError("; ".join(problems)) from e
        if problems:
            raise CLIError("; ".join(problems))
        if isinstance(self.model, DCPIDepth):
            # the networks' configs (class_path/init_args) are the model's hyper-parameters of a
            # CLI run: test/predict rebuild the networks from a checkpoint (DCPIDepth leaves them out)
            model = (getattr(self, "config_dump", None) or {}).get("model") or {}
            args = model.get("init_args") or {} if "class_path" in model else model
            for key in ("depth_net", "pose_net", "flow_net"):
                self.model.hparams[key] = args.get(key)
        strategy = self.trainer.strategy
        strategy.checkpoint_io = _GuardedCheckpointIO(strategy.checkpoint_io)
        if self._ckpt is not None and self.model is not None:
            typed = [f"--{k}" for k in _typed_keys(self.argv, "model")]
            check_fits(self.model, self._ckpt, self._ckpt_path(), typed)

    def _ckpt_path(self) -> str | None:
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
        log_dir = self.trainer.log_dir if self.trainer.logger is not None else None
        if log_dir and not self.trainer.fast_dev_run:
            # the folders this run will make: removed again if it fails before its first step
            run, new = Path(log_dir).absolute(), []
            for folder in (run, *run.parents):
                if folder.exists():
                    break
                new.append(str(folder))
            self.trainer.callbacks.append(DiscardEmptyRun(run, new))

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
            # verbose=False: the evaluation callback prints the project's table; Lightning's own
            # "Test metric" table would repeat its 27 numbers under it
            verbose = not isinstance(self.model, DCPIDepth)  # other models (FlowTraining) have no table of their own
            self.trainer.test(self.model, datamodule=self.datamodule, ckpt_path=ckpt, verbose=verbose)

    def before_test(self) -> None:
        # the same for `test` of a DCPIDepth, unless --verbose was typed
        typed = any(a == "--verbose" or a.startswith("--verbose=") for a in self.argv)
        if isinstance(self.model, DCPIDepth) and not typed:
            self.config_init[self.subcommand]["verbose"] = False



class _BuildCLI(DCPICLI):
    accept_ckpt_path = True


def _default_callbacks() -> list:
    progress = RichProgressBar(leave=True) if sys.stdout.isatty() else __import__(
        "dcpi.progress", fromlist=["LineProgress"]).LineProgress()
    return [DCPICheckpoint(), LearningRateMonitor(logging_interval="epoch"), GracefulInterrupt(), progress]


def make_cli(args: Sequence[str] | None = None, run: bool = True, build_as: str = "predict") -> DCPICLI:
    cls = DCPICLI if run else _BuildCLI
    argv = list(args) if args is not None else list(sys.argv[1:])
    cls.argv, cls.build_as = argv, build_as
    check_config_files(argv)
    try:
        return cls(
            # any LightningModule: DCPIDepth (configs/*.yaml) or dcpi.flow.FlowTraining (configs/flow/)
            model_class=L.LightningModule,
            datamodule_class=L.LightningDataModule,
            subclass_mode_model=True,
            subclass_mode_data=True,
            parser_class=HelpParser,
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


# ------------------------------------------------------------------------------- entry point
def _resume_line(argv: Sequence[str], exc: TrainingInterrupted) -> str | None:
    if not exc.checkpoint:
        return None
    args, _ = _pop_option(list(argv), "--ckpt_path")
    args, _ = _pop_option(args, "--trainer.logger.init_args.version")
    args += ["--ckpt_path", exc.checkpoint]
    run = _run_dir_of(Path(exc.checkpoint))
    if run is not None:
        args += ["--trainer.logger.init_args.version", run.name]
    prog = sys.argv[0] if sys.argv else ""
    if Path(prog).name == "dcpi":  # the console script
        return "dcpi " + shlex.join(args)
    prog = prog if prog.endswith("cli.py") else "cli.py"
    return f"python {shlex.quote(prog)} " + shlex.join(args)


def _dispatch(argv: list[str]) -> int:
    from dcpi.commands import cmd_check, cmd_export, cmd_export_gt_config, cmd_predict_media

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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("DCPI_DEBUG", "").strip() not in ("", "0") or "--traceback" in argv
    argv = join_negative_numbers([a for a in argv if a != "--traceback"])
    quiet_third_party()
    apply_from_env()  # glibc keeps freed memory between steps (dcpi.runtime; DCPI_KEEP_FREED_MEMORY=0: off)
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
