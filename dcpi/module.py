"""The DCPI-Depth LightningModule: wires the PCG and CPG streams together (paper Sect. III).

All maths lives in ``dcpi.geometry`` and ``dcpi.losses``; this module only runs the networks,
routes tensors into :func:`dcpi.losses.dcpi_objective`, applies the schedule and logs.

Which network sees which frames (Monodepth2 / paper Sect. IV-B):

* the DepthNet and the PoseNet see the colour-augmented frames (``frames_aug``);
* the FlowNet sees the un-augmented frames (``frames``), on the pair (t, t+1);
* the losses compare un-augmented frames.
"""
from __future__ import annotations

import logging
from dataclasses import asdict
from typing import Any, Literal

import lightning as L
from torch import Tensor

from dcpi import precision as _precision
from dcpi._checks import config_copy
from dcpi.eval.evaluate import validation_evaluator
from dcpi.geometry import disp_to_depth
from dcpi.losses import CPGSchedule, LossConfig, dcpi_objective
from dcpi.models import DepthNet, FlowNet, PoseNet
from dcpi.models.record import NotRecordable, network_config
from dcpi.optim import OptimConfig

log = logging.getLogger(__name__)

#: the network arguments of :class:`DCPIDepth`
NETWORKS = ("depth_net", "pose_net", "flow_net")
#: what ``load_from_checkpoint`` builds the module with: jsonargparse, as LightningCLI does, so the
#: networks' ``class_path`` / ``init_args`` in the hyper-parameters become networks again
INSTANTIATOR = "lightning.pytorch.cli.instantiate_module"


class DCPIDepth(L.LightningModule):
    """DCPI-Depth: DepthNet + PoseNet (PCG stream) and a FlowNet prior (CPG stream, BSCA).

    Args:
        depth_net: a DepthNet (``dcpi.models``), returns ``{scale: disparity}``.
        pose_net: a PoseNet with ``pose(img_t, img_s, frame_id) -> T_{t->s}``.
        flow_net: a FlowNet, ``forward(img_t, img_s) -> F_{t->s}`` in pixels; required when any
            of ``loss.cgdc``, ``loss.dpc``, ``loss.bsca`` is on. It is trained when a loss may update
            it (:meth:`dcpi.losses.LossConfig.trains_flow_net`: ``loss.bsca`` on, or ``flow`` in the
            routing of an active L_c / L_d); otherwise it is frozen (eval mode, no gradient). Its
            BatchNorm during training is the FlowNet's own setting (RAFT's ``freeze_bn``).
        frame_ids: frame offsets of a sample; 0 is the target, +1 is the CPG pair's source.
        loss: the objective's settings (:class:`dcpi.losses.LossConfig`: switches, weights,
            outlier thresholds, triangulation, de-rotation, gradient routing).
        optim: AdamW and its cosine schedule with warm restarts (:class:`dcpi.optim.OptimConfig`).
        schedule: when the CPG losses and DPC come on (:class:`dcpi.losses.CPGSchedule`).
        eval_protocol: protocol name for ``test`` (``dcpi.eval``); ``None`` asks the DataModule.
        log_images_every_n_steps: K, the interval of the diagnostics images during training (0: at
            validation only); see :mod:`dcpi.vis`.
        num_vis: qualitative test images saved in the report grid.
        diagnostics_samples: N, the fixed validation samples of the diagnostics images (0: none).
        compile: opt-in ``torch.compile`` of the DepthNet and the PoseNet, in place, when ``fit``
            sets the module up (:func:`dcpi.models.compile.compile_networks`; the first steps are
            slow while it compiles, and a C++ compiler must be installed). It changes these two
            modules only, nothing process-wide; ``test``, ``predict`` and ``export`` of a new
            process run eager.
        cpu_precision: the networks' precision on the CPU (:mod:`dcpi.precision`): ``"32"``
            (default; an unquoted YAML ``32`` too) or ``"bf16-mixed"``: the DepthNet, PoseNet and FlowNet forward passes under
            bf16 autocast, their outputs cast to float32 before the geometry and losses (which,
            like the parameters and the optimiser state, stay float32). ``fit`` stops with an error
            on a CPU without native bf16 (``avx512_bf16`` / ``amx_bf16`` / ARM ``bf16``). Training
            and validation steps only (``test``, ``predict``, ``export`` run float32).
        cpu_channels_last: the networks' parameters and image inputs in ``channels_last`` memory
            format on the CPU during ``fit`` (back to contiguous at its end). Both settings combine
            with each other and with ``compile``; on a GPU both are ignored (with a warning): the
            Trainer's ``precision`` sets the precision there.

    The module records itself: its hyper-parameters hold every argument, the three dataclasses as
    dicts and each network as the ``class_path`` / ``init_args`` of the call that built it
    (:func:`dcpi.models.record.network_config`), so ``DCPIDepth.load_from_checkpoint(path)`` and
    ``dcpi test --ckpt_path`` rebuild a model built in Python as well as one built by the CLI.
    """

    def __init__(
        self,
        depth_net: DepthNet,
        pose_net: PoseNet,
        flow_net: FlowNet | None = None,
        frame_ids: list[int] = [0, -1, 1],  # noqa: B006 - LightningCLI shows the default
        loss: LossConfig = LossConfig(),  # noqa: B008 - copied below
        optim: OptimConfig = OptimConfig(),  # noqa: B008
        schedule: CPGSchedule = CPGSchedule(),  # noqa: B008
        eval_protocol: str | None = None,
        log_images_every_n_steps: int = 500,
        num_vis: int = 8,
        diagnostics_samples: int = 4,
        compile: bool = False,
        cpu_precision: Literal["32", "bf16-mixed", 32] = "32",
        cpu_channels_last: bool = False,
    ) -> None:
        super().__init__()
        cpu_precision = str(cpu_precision)  # 32: an unquoted YAML value
        _precision.check_settings(cpu_precision, cpu_channels_last)
        loss, optim = config_copy(LossConfig, loss), config_copy(OptimConfig, optim)
        schedule = config_copy(CPGSchedule, schedule)
        # The networks' weights are in the state dict; the hyper-parameters hold how to build them
        # (their configs, not the modules). The dataclasses are stored as plain dicts (a checkpoint
        # loads with weights_only=True).
        self.save_hyperparameters(ignore=list(NETWORKS))
        self.hparams.update(loss=asdict(loss), optim=asdict(optim), schedule=asdict(schedule),
                            cpu_precision=cpu_precision)
        self._record_networks({"depth_net": depth_net, "pose_net": pose_net, "flow_net": flow_net})
        self.depth_net = depth_net
        self.pose_net = pose_net
        self.flow_net = flow_net
        if 0 not in frame_ids:
            raise ValueError(f"frame_ids must contain 0 (the target), got {frame_ids}")
        self.frame_ids = list(frame_ids)
        self.loss_cfg, self.optim_cfg, self.cpg_schedule = loss, optim, schedule
        cpg = loss.cgdc or loss.dpc or loss.bsca
        if cpg and flow_net is None:
            raise ValueError("DCPIDepth: cgdc/dpc/bsca need a flow_net (set model.flow_net or switch them off)")
        if cpg and 1 not in self.frame_ids:
            raise ValueError(f"DCPIDepth: the CPG stream uses the pair (t, t+1); frame_ids {frame_ids} lacks +1")
        if flow_net is not None:
            self._set_flow_trainable(loss.trains_flow_net())
        self.val_evaluator = validation_evaluator(loss.min_depth, loss.max_depth)
        # what compute_losses applies (on CPU tensors only); setup("fit") checks the CPU first
        self.cpu_precision, self.cpu_channels_last = cpu_precision, cpu_channels_last
        self.compile_networks = bool(compile)
        self._own_callbacks: list = []

    def _record_networks(self, nets: dict[str, Any]) -> None:
        """Each network's config in the hyper-parameters, and what ``load_from_checkpoint`` needs
        to parse them back (LightningCLI gives the last two already)."""
        for name, net in nets.items():
            try:
                self.hparams[name] = None if net is None else network_config(net)
            except NotRecordable as e:
                self.hparams.pop(name, None)
                log.warning("DCPIDepth: %s is left out of the hyper-parameters (%s): a checkpoint of this model "
                            "reloads only with the network given, load_from_checkpoint(path, %s=...)", name, e, name)
        self.hparams.setdefault("_class_path", f"{type(self).__module__}.{type(self).__qualname__}")
        self.hparams.setdefault("_instantiator", INSTANTIATOR)

    def fit_device(self) -> str:
        """The device type the fit runs on: the trainer's root device, else the module's own."""
        try:
            return self.trainer.strategy.root_device.type
        except RuntimeError:  # not attached to a trainer
            return self.device.type

    def setup(self, stage: str) -> None:
        if stage == "fit" and (self.cpu_precision != "32" or self.cpu_channels_last):
            device = self.fit_device()
            if device != "cpu":
                log.warning("cpu_precision=%s / cpu_channels_last=%s apply on the CPU only: ignored on %s "
                            "(the Trainer's precision sets the precision there)", self.cpu_precision,
                            self.cpu_channels_last, device)
            else:
                _precision.check_cpu_precision(self.cpu_precision)
                if self.cpu_channels_last:  # before compile: it specialises on the strides
                    _precision.set_memory_format(self.networks(), True)
        if stage == "fit" and self.compile_networks:
            from dcpi.models.compile import compile_networks

            compile_networks(self)

    def teardown(self, stage: str) -> None:
        if stage == "fit" and self.cpu_channels_last:
            _precision.set_memory_format(self.networks(), False)

    def networks(self) -> list:
        """The DepthNet, the PoseNet and the FlowNet (None without the CPG stream)."""
        return [self.depth_net, self.pose_net, self.flow_net]

    @property
    def min_depth(self) -> float:
        return self.loss_cfg.min_depth

    @property
    def max_depth(self) -> float:
        return self.loss_cfg.max_depth

    # ------------------------------------------------------------------ helpers
    def _set_flow_trainable(self, flag: bool) -> None:
        """True: the FlowNet is unfrozen (trained by the losses whose routing names ``flow``).
        False: frozen, eval mode."""
        self.flow_net.set_trainable(flag)

    def schedule(self) -> tuple[bool, bool]:
        """(cpg_on, dpc_on) in the current epoch."""
        try:  # a module outside a Trainer (e.g. tests calling compute_losses) has no max_epochs
            max_epochs = self.trainer.max_epochs
        except RuntimeError:
            max_epochs = None
        return self.cpg_schedule(self.current_epoch, max_epochs)

    def forward(self, image: Tensor) -> Tensor:
        """Depth (B,1,H,W) in [min_depth, max_depth] of images in [0,1]."""
        disp = self.depth_net(image)[0]
        return disp_to_depth(disp, self.min_depth, self.max_depth)[1]

    def _check_batch(self, batch: dict[str, Any]) -> None:
        for key in ("frames", "frames_aug", "K"):
            if key not in batch:
                raise KeyError(f"training batch lacks {key!r} (see docs/batch.md)")
        if "frame_ids" in batch:
            # the dataset's ids carry its stride (e.g. [0,-2,2]); their order and signs must match
            ids = [int(i) for i in batch["frame_ids"][0].tolist()]
            sign = lambda v: (v > 0) - (v < 0)
            if [sign(i) for i in ids] != [sign(i) for i in self.frame_ids]:
                raise ValueError(f"batch frame_ids {ids} do not match the model's frame_ids {self.frame_ids}")

    def run_networks(self, batch: dict[str, Any], with_flow: bool) -> tuple[dict, dict, Tensor | None]:
        """(disparities {scale: map}, poses {frame id: T_{t->s}}, flow or None) of a training batch,
        float32, with the CPU precision and memory format of ``cpu_precision`` / ``cpu_channels_last``."""
        frames, aug = batch["frames"], batch["frames_aug"]
        ti = self.frame_ids.index(0)
        on_cpu = frames.device.type == "cpu"
        cl = self.cpu_channels_last and on_cpu
        fast = cl or (self.cpu_precision != "32" and on_cpu)
        img = (lambda x: _precision.image_format(x, cl)) if fast else (lambda x: x)
        with _precision.network_autocast(self.cpu_precision, frames.device.type):
            target = img(aug[:, ti])
            disps = self.depth_net(target)
            poses = {fid: self.pose_net.pose(target, img(aug[:, i]), fid)
                     for i, fid in enumerate(self.frame_ids) if fid != 0}
            flow = None
            if with_flow:
                si = self.frame_ids.index(1)
                flow = self.flow_net(img(frames[:, ti]), img(frames[:, si]))
        if fast:  # the networks' outputs go to the geometry and the losses as float32
            disps, poses, flow = _precision.to_float32((disps, poses, flow))
        return disps, poses, flow

    def compute_losses(self, batch: dict[str, Any], cpg_on: bool, dpc_on: bool,
                       return_maps: bool = False) -> dict[str, Any]:
        """Run the networks on a batch and evaluate the objective (no maths here); ``return_maps``
        asks :func:`dcpi.losses.dcpi_objective` for its per-pixel maps too (the diagnostics' pictures)."""
        self._check_batch(batch)
        frames, K = batch["frames"], batch["K"]
        cfg = self.loss_cfg
        need_flow = cpg_on and (cfg.cgdc or cfg.bsca or (cfg.dpc and dpc_on))
        disps, poses, flow = self.run_networks(batch, need_flow)
        return dcpi_objective(frames, self.frame_ids, disps, poses, K, cfg, flow=flow, cpg_on=cpg_on,
                              dpc_on=dpc_on, pseudo_depth=batch.get("pseudo_depth"), return_maps=return_maps)

    def _log_out(self, out: dict[str, Any], stage: str, batch_size: int) -> None:
        on_step = stage == "train"
        vals = {f"{stage}/loss": out["loss"]}
        vals.update({f"{stage}/{k}": v for k, v in out["terms"].items()})
        vals.update({f"{stage}/valid_{k}": v for k, v in out["fractions"].items()})
        self.log_dict(vals, on_step=on_step, on_epoch=True, batch_size=batch_size, sync_dist=True,
                      prog_bar=False)
        self.log(f"{stage}_loss", out["loss"], on_step=False, on_epoch=True, batch_size=batch_size,
                 sync_dist=True, prog_bar=True)

    # ------------------------------------------------------------------ steps
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        cpg_on, dpc_on = self.schedule()
        out = self.compute_losses(batch, cpg_on, dpc_on)
        B = batch["frames"].shape[0]
        self._log_out(out, "train", B)
        self.log("train/cpg_on", float(cpg_on), on_step=True, on_epoch=False, batch_size=B)
        self.log("train/dpc_on", float(dpc_on), on_step=True, on_epoch=False, batch_size=B)
        return out["loss"]

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        cpg_on, dpc_on = self.schedule()
        out = self.compute_losses(batch, cpg_on, dpc_on)
        B = batch["frames"].shape[0]
        self._log_out(out, "val", B)
        if "depth_gt" in batch:  # median-scaled Abs Rel per image (dcpi.eval), averaged over the epoch
            gt = {k: batch[k].detach().cpu() for k in ("depth_gt", "eval_mask") if k in batch}
            records = [r for r in self.val_evaluator.update(out["maps"]["depth"].detach().float().cpu(), gt)
                       if not r.skipped]
            self.val_evaluator.reset()
            if records:
                abs_rel = sum(r.metrics["all"]["abs_rel"] for r in records) / len(records)
                self.log("val/abs_rel", float(abs_rel), on_epoch=True, batch_size=len(records), sync_dist=True,
                         prog_bar=True)

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        """The scaled disparity of a test batch; :class:`dcpi.callbacks.DepthTestEvaluation` scores it."""
        disp = self.depth_net(batch["image"])[0]
        return disp_to_depth(disp, self.min_depth, self.max_depth)[0]

    def configure_callbacks(self) -> list:
        from dcpi.callbacks import DepthTestEvaluation
        from dcpi.vis import Diagnostics

        # `fit` then `test` on one trainer (the CLI's test after fit) asks again: the callbacks of
        # the first call are still attached, and new ones would replace them with Lightning's
        # warning that "callbacks returned in configure_callbacks will override existing callbacks"
        try:
            attached = {id(cb) for cb in self.trainer.callbacks}
        except RuntimeError:  # not attached to a trainer
            attached = set()
        own = self._own_callbacks
        if own and all(id(cb) in attached for cb in own):
            return []
        hp = self.hparams
        self._own_callbacks = [DepthTestEvaluation(hp.eval_protocol, hp.num_vis),
                               Diagnostics(hp.diagnostics_samples, hp.log_images_every_n_steps)]
        return list(self._own_callbacks)

    def predict_step(self, batch: Any, batch_idx: int) -> Tensor:
        image = batch["image"] if isinstance(batch, dict) else batch
        return self(image)

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self) -> Any:
        params = {"depth": [p for p in self.depth_net.parameters() if p.requires_grad],
                  "pose": [p for p in self.pose_net.parameters() if p.requires_grad]}
        if self.loss_cfg.trains_flow_net() and self.flow_net is not None:
            params["flow"] = [p for p in self.flow_net.parameters() if p.requires_grad]
        return self.optim_cfg.configure(params)
