#!/usr/bin/env python
"""dcpi-depth command line.

LightningCLI subcommands (model and data in subclass mode, any ``class_path``)::

    python cli.py fit      --config configs/synthetic.yaml
    python cli.py validate --config configs/synthetic.yaml --ckpt_path last.ckpt
    python cli.py test     --config logs/.../config.yaml --ckpt_path best.ckpt
    python cli.py predict  --config logs/.../config.yaml --ckpt_path best.ckpt --input DIR|IMG|VIDEO --output OUT

Extra commands::

    python cli.py export    --config CFG --ckpt_path CKPT --output depth.onnx [--dynamic_batch]
    python cli.py score     --pred pred.npy --gt gt_depths.npz --protocol kitti_eigen
    python cli.py export-gt --data-root KITTI --split-file test_files.txt --out gt_depths.npz
"""
from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence

import lightning as L
from lightning.pytorch.callbacks import LearningRateMonitor, RichProgressBar
from lightning.pytorch.cli import LightningCLI

from dcpi.callbacks import DCPICheckpoint
from dcpi.module import DCPIDepth


class DCPICLI(LightningCLI):
    """LightningCLI with the project's default callbacks and logger."""

    #: set for the commands that build the objects without a Lightning subcommand (predict on
    #: media, export): configs saved by ``fit`` carry the run-level key ``ckpt_path``
    accept_ckpt_path = False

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

    def before_instantiate_classes(self) -> None:
        # DDP: with BSCA on, the FlowNet is trained, but the CPG warm-up epochs do not run it, so
        # its parameters get no gradient there and DDP must be told (find_unused_parameters).
        # Only the plain string "ddp" is upgraded; an explicit DDPStrategy is left as given.
        cfg = self.config.get(self.subcommand) if self.subcommand else self.config
        trainer, model = cfg.get("trainer"), cfg.get("model")
        if self.subcommand != "fit" or trainer is None or model is None or trainer.get("strategy") != "ddp":
            return
        args = model.get("init_args") or {}
        if args.get("bsca", True) and (args.get("cpg_warmup_epochs", 1) > 0
                                       or "flow" not in (args.get("bsca_grad") or [])):
            trainer["strategy"] = "ddp_find_unused_parameters_true"
            from lightning.pytorch.utilities import rank_zero_info

            rank_zero_info("BSCA: the FlowNet gets no gradient in the CPG warm-up epochs (or at all without "
                           "'flow' in bsca_grad), using strategy ddp_find_unused_parameters_true")

    def after_fit(self) -> None:
        if self.config.fit.get("test_after_fit") and not self.trainer.fast_dev_run:
            ckpt = "best" if getattr(self.trainer.checkpoint_callback, "best_model_path", "") else None
            self.trainer.test(self.model, datamodule=self.datamodule, ckpt_path=ckpt)


class _BuildCLI(DCPICLI):
    accept_ckpt_path = True


def make_cli(args: Optional[Sequence[str]] = None, run: bool = True) -> DCPICLI:
    return (DCPICLI if run else _BuildCLI)(
        model_class=DCPIDepth,
        datamodule_class=L.LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        trainer_defaults={"callbacks": [DCPICheckpoint(), LearningRateMonitor(logging_interval="epoch"),
                                        RichProgressBar(leave=True)]},
        save_config_kwargs={"overwrite": True},
        args=list(args) if args is not None else None,
        run=run,
    )


def _build(rest: list[str]) -> DCPICLI:
    """Instantiate model, data and trainer from config arguments without running anything."""
    return make_cli(rest, run=False)


def _input_size(dm) -> tuple[int, int]:
    """The network input size a DataModule trains at (its resolved ``_size()`` if it has one)."""
    if hasattr(dm, "_size"):
        h, w = dm._size()
        return int(h), int(w)
    return int(getattr(dm, "height", None) or 192), int(getattr(dm, "width", None) or 640)


def _load_weights(model: DCPIDepth, ckpt_path: Optional[str]) -> None:
    if ckpt_path is None:
        return
    import torch

    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    state = ckpt.get("state_dict", ckpt)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise RuntimeError(f"checkpoint {ckpt_path} does not match the configured model: "
                           f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
                           f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")


def cmd_predict_media(argv: list[str]) -> int:
    own = argparse.ArgumentParser(prog="cli.py predict", add_help=False)
    own.add_argument("--input", required=True)
    own.add_argument("--output", required=True)
    own.add_argument("--batch_size", type=int, default=8)
    own.add_argument("--no_video", action="store_true", help="do not write an mp4 for a video input")
    ns, rest = own.parse_known_args(argv)
    from dcpi.predict import DepthWriter, MediaDataModule

    cli = _build(rest)
    height, width = _input_size(cli.datamodule)
    dm = MediaDataModule(ns.input, height=height, width=width, batch_size=ns.batch_size)
    _load_weights(cli.model, cli.config.get("ckpt_path"))
    cli.trainer.callbacks.append(DepthWriter(ns.output, video=not ns.no_video))
    cli.trainer.predict(cli.model, datamodule=dm, return_predictions=False)
    return 0


def cmd_export(argv: list[str]) -> int:
    own = argparse.ArgumentParser(prog="cli.py export", add_help=False)
    own.add_argument("--output", required=True)
    own.add_argument("--height", type=int, default=None)
    own.add_argument("--width", type=int, default=None)
    own.add_argument("--batch_size", type=int, default=1)
    own.add_argument("--dynamic_batch", action="store_true")
    ns, rest = own.parse_known_args(argv)
    from dcpi.export import export_onnx

    cli = _build(rest)
    _load_weights(cli.model, cli.config.get("ckpt_path"))
    h, w = _input_size(cli.datamodule)
    height, width = ns.height or h, ns.width or w
    path = export_onnx(cli.model.depth_net, ns.output, height, width, ns.batch_size, ns.dynamic_batch)
    print(f"wrote {path} (input image (B,3,{height},{width}), output disparity (B,1,{height},{width}))")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    from_shell = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = argv[0] if argv else ""
    if cmd == "score":
        from dcpi.eval.score import main as score_main

        return score_main(argv[1:])
    if cmd == "export-gt":
        from dcpi.data.kitti import main as kitti_main

        return kitti_main(["export-gt", *argv[1:]])
    if cmd == "export":
        return cmd_export(argv[1:])
    if cmd == "predict" and any(a == "--input" or a.startswith("--input=") for a in argv[1:]):
        return cmd_predict_media(argv[1:])
    make_cli(None if from_shell else argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
