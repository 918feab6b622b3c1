"""dcpi-depth command line: ``dcpi`` (console script) or ``python cli.py`` (in the repository).

``fit``, ``validate`` and ``test`` are LightningCLI's subcommands (model and data in subclass mode,
any ``class_path``); ``predict``, ``export``, ``export-gt``, ``score`` and ``check`` are the
commands of :mod:`dcpi.commands`, parsed by :class:`DCPICLI` with their own options (``dcpi
--help`` lists the commands, ``dcpi NAME --help`` the options of one; README and docs/usage.md).
``--ckpt_path best`` / ``last`` outside ``fit`` pick the checkpoint of the newest run of the
config's logger; ``test``/``validate``/``predict`` with a checkpoint inside a run folder write into
that run. Errors of the project's own types end in one ``error:`` line (``--traceback`` or
``DCPI_DEBUG=1``, :mod:`dcpi.settings`, for the full trace).
"""
from __future__ import annotations

import argparse
import errno
import importlib
import inspect
import shlex
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
from jsonargparse import ArgumentParser, Namespace
from lightning.pytorch.callbacks import LearningRateMonitor, RichProgressBar
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback, instantiate_class
from lightning.pytorch.utilities import rank_zero_info
from lightning.pytorch.utilities.exceptions import SIGTERMException

from dcpi import settings
from dcpi.callbacks import DCPICheckpoint, DiscardEmptyRun, GracefulInterrupt, TrainingInterrupted
from dcpi.clitools import (
    CheckpointError,
    CLIError,
    GuardedCheckpointIO,
    HelpParser,
    check_config_files,
    check_fits,
    check_not_file,
    is_depth_model,
    join_negative_numbers,
    known_errors,
    one_line,
    original_error,
    quiet_third_party,
    read_checkpoint,
    resolve_key,
    resolve_run_checkpoint,
    run_dir_of,
    typed_keys,
)
from dcpi.commands import COMMANDS, Command
from dcpi.data.paths import data_path_problems
from dcpi.module import DCPIDepth
from dcpi.progress import LineProgress
from dcpi.runtime import apply_settings


def default_callbacks() -> list:
    """The callbacks of every run: checkpoints, the learning rate, interrupts, progress (a bar on
    a terminal, lines in a log)."""
    progress = RichProgressBar(leave=True) if sys.stdout.isatty() else LineProgress()
    return [DCPICheckpoint(), LearningRateMonitor(logging_interval="epoch"), GracefulInterrupt(), progress]


def _depth_weights_given(cfg: Namespace) -> bool:
    """Whether the depth network loads its own weights (e.g. a released model folder)."""
    try:
        return bool(cfg.get("model.init_args.depth_net.init_args.weights_path"))
    except (KeyError, AttributeError):
        return False


def _logger_args(cfg: Namespace) -> Namespace | None:
    logger = cfg.get("trainer.logger")
    if isinstance(logger, Namespace) and isinstance(logger.get("init_args"), Namespace):
        return logger.init_args
    return None


class DCPICLI(LightningCLI):
    """LightningCLI with the project's defaults (any LightningModule and DataModule in subclass
    mode, its callbacks, a TensorBoard logger under ``logs/``) and the checks of a parsed config
    before anything is built (:meth:`check_config`).

    ``DCPICLI(args=[...], run=False)`` builds the model, data and trainer of a config without
    running them (``--ckpt_path`` accepted); ``command`` (a :class:`dcpi.commands.Command`) adds
    that command's options and checks and chooses what is built. Other keyword arguments go to
    :class:`~lightning.pytorch.cli.LightningCLI`."""

    def __init__(self, args: Sequence[str] | None = None, run: bool = True, command: Command | None = None,
                 **kwargs: Any) -> None:
        self.argv = list(sys.argv[1:] if args is None else args)
        self.command = command
        self.checkpoint: dict | None = None  # the --ckpt_path file, read once
        self._run = run
        self._typed_model: dict[str, Any] = {}
        self._temp_roots: list[str] = []
        prog = {"prog": f"dcpi {command.name}", "description": command.help} if command is not None else {"prog": "dcpi"}
        kwargs.setdefault("parser_kwargs", prog)
        kwargs.setdefault("model_class", L.LightningModule)  # DCPIDepth or dcpi.flow.FlowTraining
        kwargs.setdefault("datamodule_class", L.LightningDataModule)
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("subclass_mode_data", True)
        kwargs.setdefault("parser_class", HelpParser)
        kwargs.setdefault("trainer_defaults", {"callbacks": default_callbacks()})
        kwargs.setdefault("save_config_callback", SaveConfigCallback if run else None)
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        check_config_files(self.argv)
        try:
            super().__init__(args=self.argv, run=run, **kwargs)
        except BaseException:
            self.close()
            raise
        if run:  # the run is over: remove a fast_dev_run's temporary root
            self.close()

    def close(self) -> None:
        """Remove the temporary root folder of a ``fast_dev_run`` (``run=False``: when done)."""
        while self._temp_roots:
            shutil.rmtree(self._temp_roots.pop(), ignore_errors=True)

    @staticmethod
    def subcommands() -> dict[str, set[str]]:
        """Lightning's subcommands that run a Trainer method; ``predict`` is
        :class:`dcpi.commands.Predict` (the test set or media files, one parser)."""
        return {name: skip for name, skip in LightningCLI.subcommands().items() if name != "predict"}

    @property
    def _stage(self) -> str:
        sub = self.config.get("subcommand") if self._run else None
        return sub or (self.command.name if self.command is not None else "build")

    def _cfg(self) -> Namespace:
        sub = self.config.get("subcommand") if self._run else None
        return self.config[sub] if sub else self.config

    # ------------------------------------------------------------------------------ the parser
    def add_core_arguments_to_parser(self, parser) -> None:
        if self.command is None or self.command.builds == "all":
            super().add_core_arguments_to_parser(parser)
            return
        # a data-only command reads any config, a run's saved one too, and builds its data only
        parser.add_lightning_class_args(self.trainer_class, "trainer")
        parser.add_lightning_class_args(self.model_class, "model", subclass_mode=True, required=False)
        parser.add_lightning_class_args(self.datamodule_class, "data", subclass_mode=True, required=False)

    def add_arguments_to_parser(self, parser) -> None:
        parser.help_classes = {"model": DCPIDepth}  # --help lists DCPIDepth's arguments
        parser.add_argument("--test_after_fit", type=bool, default=False,
                            help="after `fit`, run `test` on the best checkpoint and print the table")
        if not self._run:
            parser.add_argument("--ckpt_path", type=str | None, default=None,
                                help="checkpoint to load the weights from (a .ckpt file, best or last)")
            parser.add_argument("--weights_only", type=bool | None, default=None,
                                help="accepted for configs saved by fit; unused here")
        if self.command is not None:
            self.command.add_arguments(parser)
        parser.set_defaults({
            "trainer.logger": {
                "class_path": "lightning.pytorch.loggers.TensorBoardLogger",
                "init_args": {"save_dir": "logs", "name": "dcpi"},
            },
        })

    # -------------------------------------------------------------- after parsing, before Lightning
    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        self.check_config()

    def check_config(self) -> None:
        """The one place that checks a parsed config before anything is built: output folders,
        what would train nothing or score an untrained network, ``--ckpt_path best/last``, the
        command's own options, the checkpoint's file and hyper-parameters. Each problem is a
        :class:`CLIError` naming the option or file."""
        cfg, stage = self._cfg(), self._stage
        builds = self.command.builds if self.command is not None else "all"
        trainer = cfg.get("trainer") or Namespace()
        fast = bool(trainer.get("fast_dev_run"))
        self._check_output_dirs(cfg)
        if stage == "fit" and not fast:
            for key in ("max_epochs", "max_steps", "limit_train_batches"):
                if trainer.get(key) == 0:
                    raise CLIError(f"trainer.{key} is 0: nothing would be trained, and the test after fit would score "
                                   f"an untrained network as if it were a result; set trainer.{key} >= 1")
        ckpt_path = cfg.get("ckpt_path") if builds == "all" else None
        if ckpt_path in ("best", "last") and stage != "fit":
            root = self._runs_root(cfg)
            if root is None:
                raise CheckpointError(f"--ckpt_path {ckpt_path} needs a logger with save_dir and name to find the runs; "
                                      "pass a .ckpt file")
            resolved = resolve_run_checkpoint(root, ckpt_path)
            print(f"--ckpt_path {ckpt_path} -> {resolved}", file=sys.stderr)
            ckpt_path = cfg["ckpt_path"] = str(resolved)
        if self.command is not None:
            self.command.check(cfg)
        if ckpt_path and ckpt_path not in ("best", "last", "hpc"):
            # what the user typed under --model wins over the checkpoint's hyper-parameters
            for key in typed_keys(self.argv, "model"):
                full = resolve_key(cfg, key)
                if full is not None:
                    self._typed_model[full] = cfg[full]
            self.checkpoint = read_checkpoint(ckpt_path)
            self._apply_checkpoint_hparams(ckpt_path)
            cfg = self._cfg()
        if stage == "test" and not ckpt_path and not fast and not _depth_weights_given(cfg):
            raise CLIError("test needs --ckpt_path (a .ckpt file, best or last) or a released model as "
                           "--model.init_args.depth_net.init_args.weights_path DIR: without one it would score an "
                           "untrained network and write its metrics as results")
        if not self._run and not (self.command is not None and self.command.logs(cfg)):
            # predict on media and export log nothing: no logger, so no new version folder
            cfg["trainer.logger"] = False
        elif stage in ("test", "validate", "predict") and self.checkpoint is not None:
            self._redirect_logs(cfg, Path(ckpt_path), stage)
        if fast:
            # fast_dev_run writes nothing: what would go to the root folder goes to a temporary one
            tmp = tempfile.mkdtemp(prefix="dcpi-fast-dev-run-")
            self._temp_roots.append(tmp)
            cfg["trainer.default_root_dir"] = tmp

    def _check_output_dirs(self, cfg: Namespace) -> None:
        check_not_file(cfg.get("trainer.default_root_dir"), "trainer.default_root_dir")
        args = _logger_args(cfg)
        if args is not None:
            save_dir, name = args.get("save_dir"), args.get("name")
            check_not_file(save_dir, "trainer.logger.init_args.save_dir")
            if save_dir and name:
                check_not_file(str(Path(save_dir) / name), "the run folder <save_dir>/<name>")

    @staticmethod
    def _runs_root(cfg: Namespace) -> Path | None:
        args = _logger_args(cfg)
        save_dir, name = (args.get("save_dir"), args.get("name")) if args is not None else (None, None)
        if save_dir:
            return Path(save_dir) / name if name else Path(save_dir)
        return None

    def _apply_checkpoint_hparams(self, ckpt_path: str) -> None:
        """The checkpoint's hyper-parameters must parse as the current model's arguments; outside
        Lightning's subcommands they are applied here (the subcommands get them from Lightning)."""
        hp = dict(self.checkpoint.get("hyper_parameters") or {})
        hp.pop("_instantiator", None)
        if not hp:
            return
        if "_class_path" in hp:
            cls_path = hp.pop("_class_path")
            mod, _, name = cls_path.rpartition(".")
            try:
                params = inspect.signature(getattr(importlib.import_module(mod), name).__init__).parameters
            except (ImportError, AttributeError, ValueError) as e:
                raise CheckpointError(f"the model class {cls_path} of {ckpt_path} cannot be imported: {e}") from None
            if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
                unknown = sorted(k for k in hp if k not in params)
                if unknown:
                    raise CheckpointError(f"the hyper-parameters in {ckpt_path} do not fit this version's model "
                                          f"arguments: {name} has no {', '.join(unknown)} (a checkpoint of another "
                                          "version of the code)")
            hp = {"class_path": cls_path, "dict_kwargs": hp}
        sub = self.config.get("subcommand") if self._run else None
        payload = {sub: {"model": hp}} if sub else {"model": hp}
        exit_on_error, self.parser.exit_on_error = self.parser.exit_on_error, False
        try:
            merged = self.parser.parse_object(payload, self.config.clone())
        except argparse.ArgumentError as e:
            why = " ".join(str(e).split())
            raise CheckpointError(f"the hyper-parameters in {ckpt_path} do not fit this version's model arguments: "
                                  f"{why[:300]}") from None
        finally:
            self.parser.exit_on_error = exit_on_error
        if not sub:
            self.config = merged  # the checkpoint's model, then (before_instantiate_classes) what was typed

    def _redirect_logs(self, cfg: Namespace, ckpt: Path, stage: str) -> None:
        run = run_dir_of(ckpt)
        if run is None or typed_keys(self.argv, "trainer.logger") or typed_keys(self.argv, "trainer.default_root_dir"):
            return
        # the run folder spelled as fit spelled it (its ModelCheckpoint state holds that dirpath):
        # Lightning compares the two as strings and warns "dirpath has changed" otherwise
        for state in (self.checkpoint.get("callbacks") or {}).values():
            stored = state.get("dirpath") if isinstance(state, dict) else None
            if stored and Path(stored).resolve() == (run / "checkpoints").resolve():
                run = Path(stored).parent
                break
        args = _logger_args(cfg)
        if args is None:
            return
        cls = str(cfg.get("trainer.logger.class_path", ""))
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
        cfg = self._cfg()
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
        if self._stage != "fit" or trainer is None or model is None or trainer.get("strategy") != "ddp" \
                or not is_depth_model(model):
            return
        args = model.get("init_args") or {}
        loss, schedule = args.get("loss") or {}, args.get("schedule") or {}
        if loss.get("bsca", True) and (schedule.get("cpg_warmup_epochs", 1) > 0
                                       or "flow" not in (loss.get("bsca_grad") or [])):
            trainer["strategy"] = "ddp_find_unused_parameters_true"
            rank_zero_info("BSCA: the FlowNet gets no gradient in the CPG warm-up epochs (or at all without "
                           "'flow' in bsca_grad), using strategy ddp_find_unused_parameters_true")

    def instantiate_classes(self) -> None:
        cfg = self._cfg()
        if self.command is not None and self.command.builds == "data":
            data = cfg.get("data")
            self.datamodule = instantiate_class((), data.as_dict()) if data is not None else None
            self.model = self.trainer = None
            return
        # the data paths first, before any network is built (or downloaded); a run that lacks both
        # the data and the weights says both at once
        problems = data_path_problems(cfg.get("data")) if self._run else []
        try:
            super().instantiate_classes()
        except Exception as e:  # reported as one line, the cause kept for --traceback
            cause = original_error(e)
            why = str(cause) if isinstance(cause, known_errors()) else f"{type(cause).__name__}: {cause}"
            problems.append(f"cannot build the model and data: {why}")
            raise CLIError("; ".join(problems)) from e
        if problems:
            raise CLIError("; ".join(problems))
        strategy = self.trainer.strategy
        strategy.checkpoint_io = GuardedCheckpointIO(strategy.checkpoint_io)
        if self.checkpoint is not None and self.model is not None:
            typed = [f"--{k}" for k in typed_keys(self.argv, "model")]
            check_fits(self.model, self.checkpoint, cfg.get("ckpt_path"), typed)

    # --------------------------------------------------------------------- subcommand hooks
    def before_fit(self) -> None:
        if self.checkpoint is not None and "optimizer_states" not in self.checkpoint:
            raise CheckpointError(f"{self._cfg().get('ckpt_path')} holds the weights only (the best checkpoint): it "
                                  "cannot resume training; resume from last.ckpt (--ckpt_path last), or load the "
                                  "weights into a new run through the networks' weights_path")
        log_dir = self.trainer.log_dir if self.trainer.logger is not None else None
        if log_dir and not self.trainer.fast_dev_run:
            # the folders this run will make: removed again if it fails before its first step
            run, new = Path(log_dir).absolute(), []
            for folder in (run, *run.parents):
                if folder.exists():
                    break
                new.append(str(folder))
            self.trainer.callbacks.append(DiscardEmptyRun(run, new))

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
        if isinstance(self.model, DCPIDepth) and not typed_keys(self.argv, "verbose"):
            self.config_init[self.subcommand]["verbose"] = False


# ------------------------------------------------------------------------------- entry point
def run_command(command: Command, argv: Sequence[str]) -> int:
    """Parse ``argv`` for ``command`` (the config's options too unless it builds nothing), check
    it, build what it needs and run it."""
    if command.builds == "nothing":
        parser = ArgumentParser(prog=f"dcpi {command.name}", description=command.help)
        command.add_arguments(parser)
        cfg = parser.parse_args(list(argv))
        command.check(cfg)
        return command.run(cfg, None)
    cli = DCPICLI(args=argv, run=False, command=command)
    try:
        return command.run(cli.config, cli)
    finally:
        cli.close()


def _resume_line(argv: Sequence[str], exc: TrainingInterrupted) -> str | None:
    if not exc.checkpoint:
        return None
    # the later of two values of an option wins: the command as typed, then where to resume
    args = [*argv, "--ckpt_path", exc.checkpoint]
    run = run_dir_of(Path(exc.checkpoint))
    if run is not None:
        args += ["--trainer.logger.init_args.version", run.name]
    prog = sys.argv[0] if sys.argv else ""
    if Path(prog).name == "dcpi":  # the console script
        return "dcpi " + shlex.join(args)
    prog = prog if prog.endswith("cli.py") else "cli.py"
    return f"python {shlex.quote(prog)} " + shlex.join(args)


def _usage() -> str:
    lines = ["usage: dcpi COMMAND [--help] [options]  (--traceback anywhere: the full trace of an error)", "",
             "commands:"]
    for name in DCPICLI.subcommands():
        lines.append(f"  {name:<10} Lightning's Trainer.{name} on a config (--config CFG)")
    lines += [f"  {c.name:<10} {c.help}" for c in COMMANDS.values()]
    return "\n".join(lines)


def _dispatch(argv: list[str]) -> int:
    name, rest = (argv[0], argv[1:]) if argv else ("", [])
    if name in DCPICLI.subcommands():
        DCPICLI(args=argv)
        return 0
    if name in COMMANDS:
        return run_command(COMMANDS[name], rest)
    if name in ("-h", "--help"):
        print(_usage())
        return 0
    print(_usage(), file=sys.stderr)
    print(f"error: {'unknown command ' + repr(name) if name else 'no command given'}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = settings.get().debug or "--traceback" in argv
    argv = join_negative_numbers([a for a in argv if a != "--traceback"])
    quiet_third_party()
    apply_settings()  # glibc keeps freed memory between steps (dcpi.runtime, settings.keep_freed_memory)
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
    except known_errors() as e:
        if debug:
            raise
        print(f"error: {one_line(e)}  [--traceback or DCPI_DEBUG=1 for the full trace]", file=sys.stderr)
        return 2
    except OSError as e:
        if debug or e.errno != errno.ENOSPC:
            raise
        print(f"error: no space left on device{f' writing {e.filename}' if e.filename else ''}  "
              "[--traceback or DCPI_DEBUG=1 for the full trace]", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
