"""``FlowTraining``: supervised training of a flow network, the job that makes a correspondence prior.

The network (``flow_net``) is any flow net of the project (``dcpi.flow.RAFTLevelsFlowNet``,
``dcpi.models.RAFTFlowNet``, ``dcpi.models.DISFlowNet(refine=True)``), a bare torchvision RAFT, or
another ``nn.Module`` with ``forward(img_t, img_s)`` returning ``F_{t->s}`` (a tensor, or a list of
iterative predictions). It is trained on GT flow batches (``dcpi.flow.data``: ``img_t``, ``img_s``,
``flow_gt``, ``valid``, ``dynamic``) with RAFT's sequence loss (one prediction: the masked mean
error), by AdamW with a one-cycle learning rate (RAFT's recipe), and validated / tested by EPE and
Fl on all, static and dynamic pixels (``val/epe_all``, ``val/fl_dynamic``, ...; ``val/epe`` =
``val/epe_all`` is the metric to monitor).

Checkpoints rebuild the module by themselves: the hyper-parameters hold the loss and optimiser
settings and the flow net's ``{"class_path", "init_args"}`` with its weight sources switched off
(``dcpi.flow.nets.checkpoint_spec``), so ``FlowTraining.load_from_checkpoint(path,
weights_only=True)`` needs no argument. :meth:`FlowTraining.save_flow_weights` (or
:func:`export_flow_weights` from a checkpoint file) writes the file that the flow net's
``weights_path`` loads strictly.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import lightning as L
import torch
from torch import Tensor, nn

from dcpi._checks import POSITIVE, check_field_types, check_ranges, config_copy
from dcpi.models import FlowNet

from .metrics import FlowLossConfig, FlowMetrics, endpoint_error, flow_loss, masked_mean
from .nets import build_flow_net, checkpoint_spec, flow_net_spec, flow_predictions, weights_module

__all__ = ["FlowTraining", "FlowOptimConfig", "export_flow_weights"]



@dataclass
class FlowOptimConfig:
    """AdamW with ``torch.optim.lr_scheduler.OneCycleLR`` stepped per optimiser step (RAFT's
    recipe; defaults: its FlyingChairs stage, lr 4e-4, weight decay 1e-4, eps 1e-8, 5 % warm-up,
    linear annealing, no momentum cycling). RAFT also clips the gradient norm at 1: the trainer's
    ``gradient_clip_val``.

    Args:
        lr: the peak learning rate.
        weight_decay, eps: AdamW's.
        pct_start: the fraction of the steps that the learning rate rises.
        anneal_strategy: "linear" (RAFT) or "cos".
        total_steps: the schedule's length; None: the trainer's ``estimated_stepping_batches``.
    """

    lr: float = 4e-4
    weight_decay: float = 1e-4
    eps: float = 1e-8
    pct_start: float = 0.05
    anneal_strategy: str = "linear"
    total_steps: int | None = None

    def __post_init__(self) -> None:
        check_field_types(self)
        check_ranges(self, {"lr": POSITIVE, "weight_decay": (0.0, None, True, False), "eps": POSITIVE,
                            "pct_start": (0.0, 1.0, False, False), "total_steps": POSITIVE})
        if self.anneal_strategy not in ("linear", "cos"):
            raise ValueError(f"FlowOptimConfig.anneal_strategy must be 'linear' or 'cos', got {self.anneal_strategy!r}")


class FlowTraining(L.LightningModule):
    """Supervised flow training (see the module docstring).

    Args:
        flow_net: the network to train (or its ``{"class_path", "init_args"}`` config, as a
            checkpoint stores it). A ``dcpi.models.FlowNet`` is switched to trainable.
        loss: the sequence loss (:class:`dcpi.flow.FlowLossConfig`).
        optim: AdamW + one-cycle (:class:`FlowOptimConfig`).
        train_flow_updates: RAFT iterations in training (RAFT: 12); other nets ignore it.
        eval_flow_updates: RAFT iterations in validation and test; None: the net's own setting (what
            it runs as a prior, 24 for the RAFT FlowNets).
    """

    #: what the CLI's checkpoint callback (``DCPICheckpoint(monitor="auto")``) keeps the best of
    checkpoint_monitor = "val/epe"


    def __init__(
        self,
        flow_net: nn.Module,
        loss: FlowLossConfig = FlowLossConfig(),  # noqa: B008 - copied below
        optim: FlowOptimConfig = FlowOptimConfig(),  # noqa: B008
        train_flow_updates: int = 12,
        eval_flow_updates: int | None = None,
    ) -> None:
        super().__init__()
        if flow_net is None:
            raise ValueError("FlowTraining: flow_net is None. A checkpoint of a network that FlowTraining cannot describe "
                             "(not one of the project's FlowNets) does not record how to build it: pass it, "
                             "FlowTraining.load_from_checkpoint(path, flow_net=net)")
        if isinstance(flow_net, Mapping):
            spec: dict | None = checkpoint_spec(flow_net)
            flow_net = build_flow_net(flow_net)
        elif isinstance(flow_net, nn.Module):
            spec = flow_net_spec(flow_net)
        else:
            raise TypeError(f"FlowTraining: flow_net must be a torch.nn.Module or its config, got {type(flow_net).__name__}")
        if train_flow_updates < 1 or (eval_flow_updates is not None and eval_flow_updates < 1):
            raise ValueError(f"FlowTraining: flow updates must be >= 1, got train {train_flow_updates}, "
                             f"eval {eval_flow_updates}")
        loss, optim = config_copy(FlowLossConfig, loss), config_copy(FlowOptimConfig, optim)
        # plain containers only: a checkpoint loads with weights_only=True
        self.save_hyperparameters(ignore=["flow_net"])
        self.hparams.update(flow_net=spec, loss=asdict(loss), optim=asdict(optim))
        if isinstance(flow_net, FlowNet):
            flow_net.set_trainable(True)
        flow_net.train()  # Lightning keeps the modes it finds (a FlowNet built frozen is in eval mode)
        if not any(p.requires_grad for p in flow_net.parameters()):
            raise ValueError(f"FlowTraining: {type(flow_net).__name__} has no trainable parameters "
                             "(DISFlowNet needs refine=true)")
        self.flow_net = flow_net
        self.loss_cfg, self.optim_cfg = loss, optim
        self.train_flow_updates, self.eval_flow_updates = int(train_flow_updates), eval_flow_updates
        self.val_metrics, self.test_metrics = FlowMetrics(), FlowMetrics()

    # ------------------------------------------------------------------------------- running
    def forward(self, img_t: Tensor, img_s: Tensor) -> Tensor:
        """The final flow ``F_{t->s}`` at the evaluation iteration count."""
        return flow_predictions(self.flow_net, img_t, img_s, self.eval_flow_updates)[-1]

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        preds = flow_predictions(self.flow_net, batch["img_t"], batch["img_s"], self.train_flow_updates)
        loss = flow_loss(preds, batch["flow_gt"], batch["valid"], self.loss_cfg)
        bs = batch["img_t"].shape[0]
        with torch.no_grad():
            epe = masked_mean(endpoint_error(preds[-1], batch["flow_gt"]), batch["valid"].bool())
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        self.log("train/epe", epe, prog_bar=True, batch_size=bs)
        return loss

    def _evaluate(self, batch: dict, metrics: FlowMetrics) -> None:
        pred = self(batch["img_t"], batch["img_s"])
        metrics.update(pred, batch["flow_gt"], batch["valid"], batch.get("dynamic"))

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._evaluate(batch, self.val_metrics)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._evaluate(batch, self.test_metrics)

    def _log_metrics(self, stage: str, metrics: FlowMetrics) -> dict[str, float]:
        values = metrics.compute()  # summed over processes already
        metrics.reset()
        out = {f"{stage}/{k}": v for k, v in values.items()}
        out[f"{stage}/epe"] = values["epe_all"]
        for k, v in out.items():
            self.log(k, v, prog_bar=k == f"{stage}/epe")
        return out

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val", self.val_metrics)

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test", self.test_metrics)

    # ---------------------------------------------------------------------------- optimiser
    def configure_optimizers(self) -> dict:
        cfg = self.optim_cfg
        params = [p for p in self.flow_net.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, eps=cfg.eps)
        total = cfg.total_steps
        if total is None:
            est = self.trainer.estimated_stepping_batches
            if not (isinstance(est, (int, float)) and est == est and est != float("inf")):
                raise ValueError("FlowTraining: the one-cycle schedule needs its length: set trainer.max_steps or "
                                 "trainer.max_epochs, or optim.total_steps")
            total = int(est)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(int(total), 1),
                                                    pct_start=cfg.pct_start, anneal_strategy=cfg.anneal_strategy,
                                                    cycle_momentum=False)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    # ------------------------------------------------------------------------------ weights
    def flow_state_dict(self) -> dict[str, Tensor]:
        """The flow net's weights in the layout its ``weights_path`` loads (``dcpi.flow.nets.weights_module``)."""
        return {k: v.detach().cpu().clone() for k, v in weights_module(self.flow_net).state_dict().items()}

    def save_flow_weights(self, path: str | os.PathLike[str]) -> Path:
        """Write :meth:`flow_state_dict` with ``torch.save`` (a plain state dict: loads with
        ``weights_only=True``, strictly into ``flow_net.init_args.weights_path``); returns the path."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        torch.save(self.flow_state_dict(), tmp)
        os.replace(tmp, p)
        return p


def export_flow_weights(checkpoint: str | os.PathLike[str], out: str | os.PathLike[str],
                        flow_net: nn.Module | None = None) -> Path:
    """Write the flow-net weights file of a ``FlowTraining`` checkpoint (read with
    ``weights_only=True``); ``flow_net`` only for a checkpoint that cannot describe its network."""
    kw = {} if flow_net is None else {"flow_net": flow_net}
    module = FlowTraining.load_from_checkpoint(os.fspath(checkpoint), map_location="cpu", weights_only=True, **kw)
    return module.save_flow_weights(out)
