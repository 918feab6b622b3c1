"""The commands of ``dcpi`` beside Lightning's ``fit`` / ``validate`` / ``test``: ``predict`` (on the
config's test set or on media files), ``export``, ``export-gt``, ``score`` and ``check``.

Each is a :class:`Command`: its options are added to the parser of the command (the project's
:class:`~dcpi.cli.DCPICLI` parser for the commands that read a config), so ``dcpi NAME --help``
lists every option with its type and default; :meth:`Command.check` tests their values after
parsing and before anything is built; :meth:`Command.run` runs on what was built. The commands
get the built CLI as an argument and never import :mod:`dcpi.cli` (which imports them).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

from jsonargparse import ArgumentParser, Namespace

from dcpi.clitools import CLIError, check_not_file, check_output_file, load_weights, run_dir_of

#: what a command builds from its config: the model, data and trainer; the DataModule only; nothing
Builds = Literal["all", "data", "nothing"]


def _flag(parser: ArgumentParser, name: str, help: str) -> None:
    """A boolean option that may be given bare (``--name``) or with a value (``--name false``)."""
    parser.add_argument(name, type=bool, nargs="?", const=True, default=False, help=help)


def _positive(value: int, name: str) -> None:
    if value < 1:
        raise CLIError(f"{name} must be >= 1, got {value}")


def _input_size(dm: Any) -> tuple[int, int]:
    """The network input size a DataModule trains at (its ``input_size()``, the size it resolves from
    its settings or data, where it has one: the DataModules of dcpi.data do)."""
    if hasattr(dm, "input_size"):
        h, w = dm.input_size()
        return int(h), int(w)
    return int(getattr(dm, "height", None) or 192), int(getattr(dm, "width", None) or 640)


class Command:
    """One extra command: ``name``, a one-line ``help``, what it ``builds`` from the config, its
    options (:meth:`add_arguments`), the checks of their values before anything is built
    (:meth:`check`) and what it runs (:meth:`run`, given the parsed config and the built CLI)."""

    name: ClassVar[str]
    help: ClassVar[str]
    builds: ClassVar[Builds] = "all"

    def add_arguments(self, parser: ArgumentParser) -> None:
        """Add the command's own options to ``parser``."""

    def check(self, cfg: Namespace) -> None:
        """Raise :class:`CLIError` for a value that cannot work; nothing is built yet."""

    def logs(self, cfg: Namespace) -> bool:
        """Whether the run keeps the config's logger (a new folder under its save_dir)."""
        return False

    def run(self, cfg: Namespace, cli: Any) -> int:
        """Run on the objects ``cli`` built (``cli.model``, ``cli.datamodule``, ``cli.trainer``)."""
        raise NotImplementedError


# ------------------------------------------------------------------------------------ predict
class Predict(Command):
    name = "predict"
    help = ("Predict depth: on the config's test set (a stacked depth.npy) or, with --input, on an image, "
            "a folder of images or a video")

    def add_arguments(self, parser: ArgumentParser) -> None:
        parser.add_argument("--input", type=str | None, default=None,
                            help="an image, a folder of images or a video; without it: the config's test set")
        parser.add_argument("--output", type=str | None, default=None,
                            help="with --input: the output folder (default: the checkpoint's run folder, "
                                 "predict/<input name>)")
        parser.add_argument("--stack", type=str | None, default=None,
                            help="without --input: the .npy the stacked (N,H,W) depth maps are written to (default: "
                                 "depth.npy in the run's predict/ folder)")
        parser.add_argument("--batch_size", type=int, default=8, help="with --input: frames per batch")
        _flag(parser, "--no_video", "with a video --input: do not write an mp4 of the depth")
        _flag(parser, "--overwrite", "replace the files of the output folder that predict writes (.npy, .png, "
                                     "_depth.mp4); without it, a run that would replace any file stops before the "
                                     "model is built and lists them")
        parser.add_argument("--max_output_side", type=int | None, default=None,
                            help="cap on the longer side of the written depth maps, in pixels (default 4096; aspect "
                                 "ratio kept); 0: always the input's own size")
        parser.add_argument("--backend", type=Literal["eager", "onnx"], default="eager",
                            help="with --input: eager (Lightning's predict loop) or onnx (the DepthNet exported to "
                                 "ONNX, run by ONNX Runtime; optional packages onnx, onnxruntime)")

    def logs(self, cfg: Namespace) -> bool:
        return cfg.input is None  # the test set's stack goes into the run's predict/ folder

    def check(self, cfg: Namespace) -> None:
        if cfg.input is None:
            for key in ("output", "overwrite", "no_video"):
                if cfg[key]:
                    raise CLIError(f"--{key} needs --input (predict on the test set writes --stack)")
            if cfg.stack is not None:
                check_output_file(cfg.stack, "--stack")
            return
        if cfg.stack is not None:
            raise CLIError("--stack is the output of predict on the test set; with --input give --output")
        _positive(cfg.batch_size, "--batch_size")
        if cfg.max_output_side is not None and cfg.max_output_side < 0:
            raise CLIError(f"--max_output_side must be >= 0 (0: no cap), got {cfg.max_output_side}")
        from dcpi.predict import plan_outputs, require_onnx_backend, resolve_input

        if cfg.backend == "onnx":
            require_onnx_backend()  # a missing package is named before anything is built
        if cfg.output is None:
            ckpt = cfg.get("ckpt_path")
            run = run_dir_of(Path(ckpt)) if ckpt and Path(ckpt).is_file() else None
            if run is None:
                raise CLIError("predict --input needs --output (or a --ckpt_path inside a run folder, "
                               "<save_dir>/<name>/version_N/checkpoints/, to write into its predict/ folder)")
            resolve_input(cfg.input)
            cfg.output = str(run / "predict" / Path(cfg.input).stem)
        # everything about the input and the output (writable, nothing replaced without
        # --overwrite) is checked before the model is built
        plan_outputs(cfg.input, cfg.output, video=not cfg.no_video, overwrite=cfg.overwrite)

    def run(self, cfg: Namespace, cli: Any) -> int:
        from dcpi.predict import MAX_OUTPUT_SIDE, DepthWriter, MediaDataModule, StackWriter, predict_onnx

        if cfg.input is None:
            path = cfg.stack
            if path is None and not cli.trainer.fast_dev_run and cli.trainer.log_dir:
                path = str(Path(cli.trainer.log_dir) / "depth.npy")
            if path is not None:
                cli.trainer.callbacks.append(StackWriter(path))
            cli.trainer.predict(cli.model, datamodule=cli.datamodule, ckpt_path=cfg.get("ckpt_path"),
                                return_predictions=False)
            return 0
        height, width = _input_size(cli.datamodule)
        max_side = MAX_OUTPUT_SIDE if cfg.max_output_side is None else cfg.max_output_side
        dm = MediaDataModule(cfg.input, height=height, width=width, batch_size=cfg.batch_size, max_output_side=max_side)
        load_weights(cli.model, cfg.get("ckpt_path"))
        writer = DepthWriter(cfg.output, video=not cfg.no_video)
        if cfg.backend == "onnx":
            predict_onnx(cli.model, dm, writer)
        else:
            cli.trainer.callbacks.append(writer)
            cli.trainer.predict(cli.model, datamodule=dm, return_predictions=False)
        frames = f" ({dm.dataset.frames_summary()})" if dm.is_video else ""
        print(f"wrote {writer.count} depth maps to {cfg.output}{frames}")
        return 0


# ------------------------------------------------------------------------------------- export
class Export(Command):
    name = "export"
    help = "Export the trained DepthNet to ONNX, or every network's weights as .pt files"

    def add_arguments(self, parser: ArgumentParser) -> None:
        parser.add_argument("--output", type=str, required=True,
                            help="onnx: the .onnx file; pt: the folder of <network>.pt files")
        parser.add_argument("--format", type=Literal["onnx", "pt"], default="onnx",
                            help="onnx: the DepthNet's scale-0 disparity; pt: each network's state dict")
        parser.add_argument("--height", type=int | None, default=None,
                            help="onnx input height, a multiple of 32 (default: the data's)")
        parser.add_argument("--width", type=int | None, default=None,
                            help="onnx input width, a multiple of 32 (default: the data's)")
        parser.add_argument("--batch_size", type=int, default=1, help="onnx input batch size")
        _flag(parser, "--dynamic_batch", "onnx: a symbolic batch dimension")

    def check(self, cfg: Namespace) -> None:
        from dcpi.export import require

        _positive(cfg.batch_size, "--batch_size")
        for key in ("height", "width"):
            v = cfg[key]
            if v is not None and (v < 32 or v % 32):
                raise CLIError(f"--{key} must be a positive multiple of 32, got {v}")
        if cfg.format == "onnx":
            require("onnx")  # before anything is built
            check_output_file(cfg.output, "--output")
        else:
            check_not_file(cfg.output, "--output")

    def run(self, cfg: Namespace, cli: Any) -> int:
        from dcpi.export import export_onnx, export_state_dicts

        load_weights(cli.model, cfg.get("ckpt_path"))
        if cfg.format == "pt":
            nets = {k: getattr(cli.model, k, None) for k in ("depth_net", "pose_net", "flow_net")}
            for name, path in export_state_dicts(nets, cfg.output).items():
                print(f"wrote {path} (load with --model.init_args.{name}.init_args.weights_path {path})")
            return 0
        h, w = _input_size(cli.datamodule)
        height, width = cfg.height or h, cfg.width or w
        path = export_onnx(cli.model.depth_net, cfg.output, height, width, cfg.batch_size, cfg.dynamic_batch)
        print(f"wrote {path} (input image (B,3,{height},{width}), output disparity (B,1,{height},{width}))")
        return 0


# --------------------------------------------------------------------------------- data only
class Check(Command):
    name = "check"
    help = "Read every file a run of the config would read and list every problem at once"
    builds = "data"

    def add_arguments(self, parser: ArgumentParser) -> None:
        parser.add_argument("--num_workers", type=int, default=2, help="processes reading the files")

    def check(self, cfg: Namespace) -> None:
        if cfg.get("data") is None:
            raise CLIError("check needs a config with a data section (--config CFG)")
        if cfg.num_workers < 0:
            raise CLIError(f"--num_workers must be >= 0, got {cfg.num_workers}")

    def run(self, cfg: Namespace, cli: Any) -> int:
        from dcpi.data.check import check_data

        t0 = time.perf_counter()
        problems = check_data(cli.datamodule, stages=("fit", "test"), num_workers=cfg.num_workers)
        dt = time.perf_counter() - t0
        for p in problems:
            print(str(p))
        errors = [p for p in problems if p.severity == "error"]
        if problems:
            print(f"check: {len(errors)} error(s), {len(problems) - len(errors)} warning(s) in {dt:.1f} s",
                  file=sys.stderr)
            return 1 if errors else 0
        print(f"check: no problem found ({dt:.1f} s)")
        return 0


class ExportGT(Command):
    name = "export-gt"
    help = ("Write the test set's ground truth (with its evaluation and dynamic masks) as the pickle-free npz "
            "that score reads: of a config's data, or of KITTI raw (--data-root, --split-file)")
    builds = "data"

    def add_arguments(self, parser: ArgumentParser) -> None:
        parser.add_argument("--out", type=str, required=True, help="the .npz file to write")
        parser.add_argument("--data-root", type=str | None, default=None,
                            help="KITTI raw root (date folders), instead of a config's data")
        parser.add_argument("--split-file", type=str | None, default=None,
                            help="with --data-root: the split file, e.g. splits/eigen/test_files.txt")
        parser.add_argument("--split", type=Literal["eigen", "eigen_benchmark"], default="eigen",
                            help="with --data-root: eigen (velodyne points) or eigen_benchmark (KITTI's dense GT)")

    def check(self, cfg: Namespace) -> None:
        check_output_file(cfg.out, "--out")
        if cfg.data_root is not None:
            if cfg.split_file is None:
                raise CLIError("export-gt --data-root needs --split-file (e.g. splits/eigen/test_files.txt)")
            if cfg.get("data") is not None:
                raise CLIError("export-gt takes either a config's data (--config) or --data-root, not both")
        elif cfg.get("data") is None:
            raise CLIError("export-gt needs --config CFG (its data's test set) or --data-root and --split-file "
                           "(KITTI raw)")

    def run(self, cfg: Namespace, cli: Any) -> int:
        from dcpi.gt_file import write_gt_file

        if cfg.data_root is not None:
            from dcpi.data.kitti import export_gt_depths

            out = export_gt_depths(cfg.data_root, cfg.split_file, cfg.out, cfg.split)
            print(f"wrote {out}")
            return 0
        dm = cli.datamodule
        dm.prepare_data()
        dm.setup("test")
        ds = getattr(dm, "test_set", None)
        if ds is None:
            raise CLIError(f"{type(dm).__name__} has no test set")
        items = []
        for i in range(len(ds)):
            s = ds[i]
            items.append({key: s[key] for key in ("depth_gt", "eval_mask", "dynamic_mask") if key in s})
        if not items:
            raise CLIError(f"the test set of {type(dm).__name__} is empty: no GT to export")
        out = write_gt_file(cfg.out, items)
        print(f"wrote {out}: {len(ds)} test GT maps (with their masks), in test-set order")
        return 0


# ------------------------------------------------------------------------------- no config
class Score(Command):
    name = "score"
    help = "Score saved depth or disparity predictions against a GT file"
    builds = "nothing"

    def add_arguments(self, parser: ArgumentParser) -> None:
        from dcpi.eval.protocols import SCALINGS, list_protocols

        parser.add_argument("--pred", type=str, required=True, help=".npy with (N,H,W) or (N,1,H,W) predictions")
        parser.add_argument("--gt", type=str, required=True,
                            help="gt_depths.npz (key 'data', Monodepth2 layout), export-gt's npz, or .npy")
        parser.add_argument("--protocol", type=Literal[tuple(list_protocols())], default="kitti_eigen",
                            help="the evaluation protocol (crop, depth range, scaling)")
        parser.add_argument("--kind", type=Literal["disp", "depth"], default="disp", help="what --pred holds")
        parser.add_argument("--scaling", type=Literal[tuple(SCALINGS)] | None, default=None,
                            help="override the protocol's scaling")
        parser.add_argument("--fixed-scale", type=float | None, default=None,
                            help="scale factor (implies --scaling fixed)")
        parser.add_argument("--min-depth", type=float | None, default=None, help="override the protocol's")
        parser.add_argument("--max-depth", type=float | None, default=None, help="override the protocol's")
        parser.add_argument("--region-scaling", type=Literal["shared", "per_region"], default="shared",
                            help="one median scale for all regions, or one per region")
        parser.add_argument("--out-dir", type=str | None, default=None,
                            help="write metrics.json/.csv/_latex.txt/.md here")
        parser.add_argument("--format", type=Literal["markdown", "plain"], default="markdown",
                            help="the printed table")

    def check(self, cfg: Namespace) -> None:
        check_not_file(cfg.out_dir, "--out-dir")

    def run(self, cfg: Namespace, cli: Any) -> int:
        from dcpi.eval.external import evaluate_saved_predictions
        from dcpi.eval.report import format_report

        overrides: dict[str, Any] = {}
        if cfg.fixed_scale is not None:
            overrides.update(fixed_scale=cfg.fixed_scale, scaling=cfg.scaling or "fixed")
        elif cfg.scaling is not None:
            overrides["scaling"] = cfg.scaling
        for key in ("min_depth", "max_depth"):
            if cfg[key] is not None:
                overrides[key] = cfg[key]
        try:
            results = evaluate_saved_predictions(cfg.pred, cfg.gt, cfg.protocol, kind=cfg.kind,
                                                 region_scaling=cfg.region_scaling, out_dir=cfg.out_dir, **overrides)
        except (RuntimeError, ValueError) as e:  # EvalInputError included: the message names the file
            raise CLIError(str(e)) from e
        print(format_report(results, fmt=cfg.format))
        return 0


#: the extra commands by name
COMMANDS: dict[str, Command] = {c.name: c for c in (Predict(), Export(), ExportGT(), Score(), Check())}
