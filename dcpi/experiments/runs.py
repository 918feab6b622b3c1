"""Model, data and trainer of one experiment unit, built the way ``dcpi fit`` builds them.

A unit is a list of config files (``configs/synthetic.yaml``, a row of ``configs/ablation/``,
...) plus overrides in the CLI's own dotted syntax (``model.init_args.loss.cgdc=false``,
``trainer.max_steps=200``, ``seed_everything=1``), parsed by :class:`dcpi.cli.DCPICLI` without a
subcommand: the defaults are those of the configs and the typed dataclasses, nothing else.
:func:`resolved` is the unit's whole configuration as parsed; its hash (with the data's
``meta.json``, :mod:`dcpi.experiments.records`) is the unit's cache key.
"""
from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch

#: what an experiment's trainer does not do: log, checkpoint (the protocols save their own),
#: validate, draw progress bars. Before the caller's overrides, which may change them.
QUIET_TRAINER = ("trainer.enable_checkpointing=false", "trainer.enable_progress_bar=false",
                 "trainer.enable_model_summary=false", "trainer.limit_val_batches=0")
#: keys of the resolved config that do not change a result (left out of the cache keys)
NOT_IN_KEY = ("config", "data.init_args.num_workers", "data.init_args.pin_memory", "trainer.default_root_dir",
              "trainer.enable_progress_bar", "trainer.enable_model_summary", "trainer.logger", "trainer.callbacks",
              "model.init_args.log_images_every_n_steps", "trainer.log_every_n_steps", "test_after_fit",
              "ckpt_path", "weights_only")


@dataclass
class Unit:
    """What :func:`build` made: the model, the datamodule, the trainer and the resolved config."""

    model: L.LightningModule
    datamodule: L.LightningDataModule
    trainer: L.Trainer
    config: dict


def cli_args(configs: Sequence[str | Path], overrides: Sequence[str] = ()) -> list[str]:
    """The command line of ``configs`` + ``overrides`` (each ``key=value``, the key dotted as in
    ``--key=value``; a leading ``--`` is accepted)."""
    args = []
    for c in configs:
        if not Path(c).is_file():
            raise FileNotFoundError(f"config file {c} not found")
        args.append(f"--config={c}")
    for o in overrides:
        key, sep, _ = str(o).removeprefix("--").partition("=")
        if not sep or not key or " " in key:
            raise ValueError(f"override {o!r}: expected key=value with a dotted key, e.g. model.init_args.loss.cgdc=false")
        args.append("--" + str(o).removeprefix("--"))
    return args


def build(configs: Sequence[str | Path], overrides: Sequence[str] = ()) -> Unit:
    """Parse ``configs`` + ``overrides`` with the CLI's parser (seeded by ``seed_everything``) and
    build the model, data and a quiet trainer (:data:`QUIET_TRAINER`, no logger, none of the CLI's
    default callbacks: the protocols add their own)."""
    from dcpi.cli import DCPICLI

    with warnings.catch_warnings():  # the driver's own command line is in sys.argv, by design not parsed here
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
        cli = DCPICLI(args=cli_args(configs, [*QUIET_TRAINER, *overrides]), run=False, trainer_defaults={},
                      save_config_callback=None)
    return Unit(cli.model, cli.datamodule, cli.trainer, resolved(cli.config))


def resolved(config: Any) -> dict:
    """A parsed config as a JSON-able dict (jsonargparse Namespaces, paths and tuples flattened)."""

    as_dict = config.as_dict() if hasattr(config, "as_dict") else dict(config)
    return json.loads(json.dumps(as_dict, default=str))


def key_config(config: dict) -> dict:
    """``config`` without the keys of :data:`NOT_IN_KEY` and the paths of the config files it was
    read from (``config``, ``__path__``): where they are, how loudly and with how many workers a
    unit runs does not change its result."""
    def strip(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: strip(v) for k, v in node.items() if k != "__path__"}
        return [strip(v) for v in node] if isinstance(node, list) else node

    out = strip(json.loads(json.dumps(config)))
    for dotted in NOT_IN_KEY:
        node, *path = dotted.split(".")
        parent, name = out, node
        for part in path:
            parent = parent.get(name) if isinstance(parent, dict) else None
            name = part
        if isinstance(parent, dict):
            parent.pop(name, None)
    return out


def lookup(config: dict, dotted: str) -> Any:
    """The value at a dotted key of a resolved config (``KeyError`` naming the key if absent)."""
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise KeyError(f"{dotted}: not in the resolved config")
        node = node[part]
    return node


def is_pcg_only(config: dict) -> bool:
    """Whether a resolved DCPIDepth config trains the PCG stream only (CGDC, DPC and BSCA off)."""
    loss = lookup(config, "model.init_args.loss")
    return not any(bool(loss.get(k)) for k in ("cgdc", "dpc", "bsca"))


def train_batches(unit: Unit) -> int:
    """The optimizer steps of one epoch: the training loader's length, cut by the trainer's
    ``limit_train_batches`` (a count, or a fraction of the loader)."""
    dm = unit.datamodule
    dm.prepare_data()
    dm.setup("fit")
    n = len(dm.train_dataloader())
    limit = unit.trainer.limit_train_batches
    if isinstance(limit, int):
        return min(n, limit)
    return min(n, max(1, math.floor(n * float(limit))))


def net_weights(ckpt: str | Path, nets: Sequence[str] = ("depth_net", "pose_net")) -> dict[str, dict]:
    """The state dicts of ``nets`` from a Lightning checkpoint or from a file of
    ``{net: state_dict}`` (the staged protocol's Stage A weights)."""
    state = torch.load(ckpt, map_location="cpu", weights_only=True)  # tensors and plain data only: no pickle code runs
    if "state_dict" in state:
        sd = state["state_dict"]
        return {n: {k.removeprefix(n + "."): v for k, v in sd.items() if k.startswith(n + ".")} for n in nets}
    missing = [n for n in nets if n not in state]
    if missing:
        raise KeyError(f"{ckpt}: no {', '.join(missing)} weights")
    return {n: state[n] for n in nets}


def load_nets(model: torch.nn.Module, weights: dict[str, dict]) -> None:
    """Load ``{net: state_dict}`` into ``model``'s networks (strict: every tensor must match)."""
    for name, sd in weights.items():
        getattr(model, name).load_state_dict(sd)



@dataclass
class Plan:
    """A unit planned for exactly ``steps`` optimizer steps over whole epochs of ``per_epoch``
    batches (the last one cut short): its configs, its overrides with ``trainer.max_steps`` /
    ``trainer.max_epochs`` (and with ``anneal`` one cosine cycle of the lr over those epochs,
    ``model.init_args.optim.lr_cycle_epochs``), and ``key_config``: the resolved config of the
    unit (:func:`key_config`), the source of its cache key."""

    configs: list[str]
    overrides: list[str]
    per_epoch: int
    key_config: dict

    def build(self) -> Unit:
        return build(self.configs, self.overrides)


def plan_steps(configs: Sequence[str | Path], overrides: Sequence[str], steps: int, anneal: bool = False) -> Plan:
    """:class:`Plan` of ``configs`` + ``overrides`` for ``steps`` steps. The epoch length is the
    one the configs give (:func:`train_batches` of a first build)."""
    from dcpi.experiments.records import epochs_for

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    extra = [f"trainer.max_steps={steps}"]
    probe = build(configs, [*overrides, *extra])
    per_epoch = train_batches(probe)
    epochs = epochs_for(steps, per_epoch)
    extra.append(f"trainer.max_epochs={epochs}")
    if anneal:
        extra.append(f"model.init_args.optim.lr_cycle_epochs={epochs}")
    cfg = key_config(probe.config)
    cfg["trainer"]["max_epochs"] = epochs  # what the extra overrides set: the key of the unit that runs
    if anneal:
        cfg["model"]["init_args"]["optim"]["lr_cycle_epochs"] = epochs
    return Plan([str(c) for c in configs], [*overrides, *extra], per_epoch, cfg)
