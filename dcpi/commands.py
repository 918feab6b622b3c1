"""The commands of ``dcpi`` that are not Lightning subcommands: predict on media files,
export, the data check and export-gt from a config (``score`` and KITTI's export-gt live in
``dcpi.eval.score`` / ``dcpi.data.kitti``)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import lightning as L
from jsonargparse import Namespace

from dcpi.cli import _BuildCLI, make_cli
from dcpi.clitools import CLIError, _check_not_file, _check_output_file, _pop_option, _run_dir_of, load_weights
from dcpi.module import DCPIDepth


def _build(rest: list[str], build_as: str = "predict"):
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
    own = argparse.ArgumentParser(prog="dcpi predict", add_help=False)
    own.add_argument("--input", required=True)
    own.add_argument("--output", default=None,
                     help="output folder (default: the checkpoint's run folder, predict/<input name>)")
    own.add_argument("--batch_size", type=int, default=8)
    own.add_argument("--no_video", action="store_true", help="do not write an mp4 for a video input")
    own.add_argument("--overwrite", action="store_true",
                     help="replace the files of the output folder that predict writes (.npy, .png, _depth.mp4); "
                          "without it, a run that would replace any file stops before the model is built and lists them")
    own.add_argument("--max_output_side", type=int, default=None,
                     help="cap on the longer side of the written depth maps, in pixels (default 4096; aspect ratio "
                          "kept); 0: always the input's own size")
    own.add_argument("--backend", choices=("eager", "onnx"), default="eager",
                     help="eager: Lightning's predict loop; onnx: the DepthNet exported to ONNX, run by ONNX Runtime "
                          "(optional packages onnx, onnxruntime)")
    ns, rest = own.parse_known_args(argv)
    _positive(ns.batch_size, "--batch_size")
    if ns.max_output_side is not None and ns.max_output_side < 0:
        raise CLIError(f"--max_output_side must be >= 0 (0: no cap), got {ns.max_output_side}")
    from dcpi.predict import (
        MAX_OUTPUT_SIDE,
        DepthWriter,
        MediaDataModule,
        plan_outputs,
        predict_onnx,
        require_onnx_backend,
        resolve_input,
    )

    if ns.backend == "onnx":
        require_onnx_backend()  # a missing package is named before anything is built

    output = ns.output
    if output is None:
        _, ckpt = _pop_option(list(rest), "--ckpt_path")
        run = _run_dir_of(Path(ckpt)) if ckpt and Path(ckpt).is_file() else None
        if run is None:
            raise CLIError("predict --input needs --output (or a --ckpt_path inside a run folder, "
                           "<save_dir>/<name>/version_N/checkpoints/, to write into its predict/ folder)")
        resolve_input(ns.input)
        output = str(run / "predict" / Path(ns.input).stem)
    # everything about the input and the output (writable, nothing replaced without --overwrite)
    # is checked before the model is built
    plan_outputs(ns.input, output, video=not ns.no_video, overwrite=ns.overwrite)
    cli = _build(rest, "predict")
    height, width = _input_size(cli.datamodule)
    max_side = MAX_OUTPUT_SIDE if ns.max_output_side is None else ns.max_output_side
    dm = MediaDataModule(ns.input, height=height, width=width, batch_size=ns.batch_size, max_output_side=max_side)
    load_weights(cli.model, cli.config.get("ckpt_path"))
    writer = DepthWriter(output, video=not ns.no_video)
    if ns.backend == "onnx":
        predict_onnx(cli.model, dm, writer)
    else:
        cli.trainer.callbacks.append(writer)
        cli.trainer.predict(cli.model, datamodule=dm, return_predictions=False)
    frames = f" ({dm.dataset.frames_summary()})" if dm.is_video else ""
    print(f"wrote {writer.count} depth maps to {output}{frames}")
    return 0


def cmd_export(argv: list[str]) -> int:
    own = argparse.ArgumentParser(prog="dcpi export", add_help=False)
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

    own = argparse.ArgumentParser(prog="dcpi check", add_help=False)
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
    masks) in the pickle-free layout of :mod:`dcpi.gt_file`, which ``score`` reads."""
    from dcpi.gt_file import write_gt_file

    own = argparse.ArgumentParser(prog="dcpi export-gt", add_help=False)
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
    items = []
    for i in range(len(ds)):
        s = ds[i]
        items.append({key: s[key] for key in ("depth_gt", "eval_mask", "dynamic_mask") if key in s})
    if not items:
        raise CLIError(f"the test set of {type(dm).__name__} is empty: no GT to export")
    out = write_gt_file(out, items)
    print(f"wrote {out}: {len(ds)} test GT maps (with their masks), in test-set order")
    return 0
