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
from typing import Any, Literal, Optional

import lightning as L
import torch
from torch import Tensor, nn

from dcpi.losses import LossConfig, cpg_schedule, dcpi_objective
from dcpi.losses.objective import GradTarget
from dcpi.geometry import disp_to_depth

log = logging.getLogger(__name__)


class DCPIDepth(L.LightningModule):
    """DCPI-Depth: DepthNet + PoseNet (PCG stream) and a FlowNet prior (CPG stream, BSCA).

    Args:
        depth_net: a DepthNet (``dcpi.models``), returns ``{scale: disparity}``.
        pose_net: a PoseNet with ``pose(img_t, img_s, frame_id) -> T_{t->s}``.
        flow_net: a FlowNet, ``forward(img_t, img_s) -> F_{t->s}`` in pixels; required when any
            of ``cgdc``, ``dpc``, ``bsca`` is on.
        frame_ids: frame offsets of a sample; 0 is the target, +1 is the CPG pair's source.
        cgdc, dpc, bsca: switches of L_c (eq. 7), L_d (eq. 15) and BSCA (eq. 16). With ``bsca``
            off the FlowNet is frozen (eval mode, no gradient) and L_b is not computed.
        cpg_weight: lambda in ``L_pcg + lambda (L_c + dpc_weight L_d + bsca_weight L_b)``; 0.01
            as in the official release (the paper states no value).
        cgdc_outlier, dpc_outlier, bsca_outlier: relative-error outlier thresholds (official
            release: 2, 0.2, 0.5); ``None`` disables a mask.
        triangulation: ``"lsq"`` (default) or ``"paper"`` (eq. 6 as printed).
        photometric_mean: ``"valid"``: eq. (2) averaged over the auto-mask's pixels only;
            ``"all"``: Monodepth2's / the release's mean over every pixel of min(reprojection,
            identity) errors (docs/fidelity.md, section 5).
        derotation: ``"homography"`` (default, exact) or ``"subtract"`` (eq. 9 as printed, first
            order in the rotation; see docs/fidelity.md).
        cgdc_grad, dpc_grad, bsca_grad: which of ``depth``, ``pose`` (the full ``T``),
            ``pose_tz`` (its ``t_z`` only, the release's L_c) and ``flow`` each loss may update
            (paper: FlowNet only through L_b; the release's L_b is ``[flow]``).
        cpg_warmup_epochs: CPG losses are off for this many epochs (1 in the release).
        dpc_start_fraction: DPC starts at the first epoch ``e > fraction * max_epochs`` (the
            release: epoch 21 of 30).
        dpc_start_epoch: an explicit first DPC epoch (overrides the fraction).
        lr, pose_lr, flow_lr, weight_decay: AdamW (paper: 1e-4, wd 1e-2); ``None`` = ``lr``.
        lr_min, lr_cycle_epochs, lr_cycle_decay: cosine annealing with warm restarts
            (paper: 1e-4 -> 5e-6, 31 epochs, decay 0.9); ``lr_min`` is one absolute floor.
        pose_lr_min: the pose group's floor (the release: 1e-5); ``None`` = ``lr_min``.
        eval_protocol: protocol name for ``test`` (``dcpi.eval``); ``None`` asks the DataModule.
        log_images_every_n_steps: TensorBoard image interval (0 disables).
        num_vis: qualitative test images saved in the report grid.
    """

    def __init__(
        self,
        depth_net: nn.Module,
        pose_net: nn.Module,
        flow_net: Optional[nn.Module] = None,
        frame_ids: list[int] = [0, -1, 1],
        min_depth: float = 0.1,
        max_depth: float = 100.0,
        cgdc: bool = True,
        dpc: bool = True,
        bsca: bool = True,
        cpg_weight: float = 0.01,
        dpc_weight: float = 0.2,
        bsca_weight: float = 0.2,
        cgdc_outlier: Optional[float] = 2.0,
        dpc_outlier: Optional[float] = 0.2,
        bsca_outlier: Optional[float] = 0.5,
        triangulation: Literal["lsq", "paper"] = "lsq",
        derotation: Literal["subtract", "homography"] = "homography",
        min_parallax: float = 0.1,
        automask: bool = True,
        photometric_mean: Literal["valid", "all"] = "valid",
        smoothness_weight: float = 1e-3,
        ssim_alpha: float = 0.85,
        normal_weight: float = 0.0,
        cgdc_grad: list[GradTarget] = ["depth", "pose"],
        dpc_grad: list[GradTarget] = ["depth", "pose"],
        bsca_grad: list[GradTarget] = ["depth", "pose", "flow"],
        cpg_warmup_epochs: int = 1,
        dpc_start_fraction: float = 2.0 / 3.0,
        dpc_start_epoch: Optional[int] = None,
        lr: float = 1e-4,
        pose_lr: Optional[float] = None,
        flow_lr: Optional[float] = None,
        weight_decay: float = 1e-2,
        lr_min: float = 5e-6,
        pose_lr_min: Optional[float] = None,
        lr_cycle_epochs: int = 31,
        lr_cycle_decay: float = 0.9,
        eval_protocol: Optional[str] = None,
        log_images_every_n_steps: int = 500,
        num_vis: int = 8,
    ) -> None:
        super().__init__()
        # Built by LightningCLI, the hyper-parameters are the *config* (class_path/init_args of the
        # three networks), which is what lets `test`/`predict` rebuild the model from a checkpoint.
        # Built directly in Python, the networks are objects: keep them out of the hparams (their
        # weights are in the state dict already).
        from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters

        by_cli = _given_hyperparameters.get() is not None
        self.save_hyperparameters(ignore=None if by_cli else ["depth_net", "pose_net", "flow_net"])
        self.depth_net = depth_net
        self.pose_net = pose_net
        self.flow_net = flow_net
        if 0 not in frame_ids:
            raise ValueError(f"frame_ids must contain 0 (the target), got {frame_ids}")
        self.frame_ids = list(frame_ids)
        self.loss_cfg = LossConfig(
            ssim_alpha=ssim_alpha, automask=automask, photometric_mean=photometric_mean, smoothness_weight=smoothness_weight,
            min_depth=min_depth, max_depth=max_depth, cgdc=cgdc, dpc=dpc, bsca=bsca,
            cpg_weight=cpg_weight, dpc_weight=dpc_weight, bsca_weight=bsca_weight,
            cgdc_outlier=cgdc_outlier, dpc_outlier=dpc_outlier, bsca_outlier=bsca_outlier,
            triangulation=triangulation, derotation=derotation, min_parallax=min_parallax,
            normal_weight=normal_weight, cgdc_grad=list(cgdc_grad), dpc_grad=list(dpc_grad),
            bsca_grad=list(bsca_grad),
        )
        if (cgdc or dpc or bsca) and flow_net is None:
            raise ValueError("DCPIDepth: cgdc/dpc/bsca need a flow_net (set model.flow_net or switch them off)")
        if (cgdc or dpc or bsca) and 1 not in self.frame_ids:
            raise ValueError(f"DCPIDepth: the CPG stream uses the pair (t, t+1); frame_ids {frame_ids} lacks +1")
        if flow_net is not None:
            self._set_flow_trainable(bsca)
        self.evaluator = None

    # ------------------------------------------------------------------ helpers
    def _set_flow_trainable(self, flag: bool) -> None:
        """BSCA on: the FlowNet is unfrozen and trained by L_b only. Off: frozen, eval mode."""
        fn = self.flow_net
        if hasattr(fn, "set_trainable"):
            fn.set_trainable(flag)
        else:
            for p in fn.parameters():
                p.requires_grad_(flag)
            if not flag:
                fn.eval()

    def schedule(self) -> tuple[bool, bool]:
        max_epochs = self.trainer.max_epochs if self._trainer is not None else None
        return cpg_schedule(self.current_epoch, max_epochs, self.hparams.cpg_warmup_epochs,
                            self.hparams.dpc_start_fraction, self.hparams.dpc_start_epoch)

    def forward(self, image: Tensor) -> Tensor:
        """Depth (B,1,H,W) in [min_depth, max_depth] of images in [0,1]."""
        disp = self.depth_net(image)[0]
        return disp_to_depth(disp, self.hparams.min_depth, self.hparams.max_depth)[1]

    def _check_batch(self, batch: dict[str, Any]) -> None:
        for key in ("frames", "frames_aug", "K"):
            if key not in batch:
                raise KeyError(f"training batch lacks {key!r} (see docs/batch.md)")
        if "frame_ids" in batch:
            # the dataset's ids carry its stride (e.g. [0,-2,2]); their order and signs must match
            ids = [int(i) for i in batch["frame_ids"][0].tolist()]
            sign = lambda v: (v > 0) - (v < 0)  # noqa: E731
            if [sign(i) for i in ids] != [sign(i) for i in self.frame_ids]:
                raise ValueError(f"batch frame_ids {ids} do not match the model's frame_ids {self.frame_ids}")

    def compute_losses(self, batch: dict[str, Any], cpg_on: bool, dpc_on: bool) -> dict[str, Any]:
        """Run the networks on a batch and evaluate the objective (no maths here)."""
        self._check_batch(batch)
        frames, aug, K = batch["frames"], batch["frames_aug"], batch["K"]
        ti = self.frame_ids.index(0)
        disps = self.depth_net(aug[:, ti])
        poses = {fid: self.pose_net.pose(aug[:, ti], aug[:, i], fid)
                 for i, fid in enumerate(self.frame_ids) if fid != 0}
        cfg = self.loss_cfg
        need_flow = cpg_on and (cfg.cgdc or cfg.bsca or (cfg.dpc and dpc_on))
        flow = None
        if need_flow:
            si = self.frame_ids.index(1)
            flow = self.flow_net(frames[:, ti], frames[:, si])
        return dcpi_objective(frames, self.frame_ids, disps, poses, K, cfg, flow=flow, cpg_on=cpg_on,
                              dpc_on=dpc_on, pseudo_depth=batch.get("pseudo_depth"))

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
        n = self.hparams.log_images_every_n_steps
        if n and self.global_step % n == 0:
            self._log_images(batch, out)
        return out["loss"]

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        cpg_on, dpc_on = self.schedule()
        out = self.compute_losses(batch, cpg_on, dpc_on)
        B = batch["frames"].shape[0]
        self._log_out(out, "val", B)
        if "depth_gt" in batch:
            from dcpi.eval.metrics import compute_depth_metrics

            pred = out["maps"]["depth"].detach()
            gt = batch["depth_gt"]
            rels = []
            for b in range(B):
                m = (gt[b] > self.hparams.min_depth) & (gt[b] < self.hparams.max_depth)
                if "eval_mask" in batch:
                    m = m & batch["eval_mask"][b].bool()
                if m.sum() < 10:
                    continue
                p, g = pred[b][m], gt[b][m]
                p = p * (g.median() / p.median())
                rels.append(compute_depth_metrics(g.cpu().numpy(), p.cpu().numpy())["abs_rel"])
            if rels:
                self.log("val/abs_rel", float(sum(rels) / len(rels)), on_epoch=True, batch_size=len(rels),
                         sync_dist=True, prog_bar=True)

    def on_test_epoch_start(self) -> None:
        from dcpi.eval.evaluate import DepthEvaluator

        name = self.hparams.eval_protocol
        dm = getattr(self.trainer, "datamodule", None)
        if name is None:
            name = getattr(dm, "eval_protocol", None) or "kitti_eigen"
        self.evaluator = DepthEvaluator(name, pred_kind="disp", num_vis=self.hparams.num_vis)

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        disp = self.depth_net(batch["image"])[0]
        scaled, _ = disp_to_depth(disp, self.hparams.min_depth, self.hparams.max_depth)
        self.evaluator.update(scaled.detach().float().cpu(), {k: (v.cpu() if torch.is_tensor(v) else v)
                                                              for k, v in batch.items()})

    def on_test_epoch_end(self) -> None:
        from dcpi.eval.report import format_report

        ev = self.evaluator
        if self.trainer.world_size > 1:
            import torch.distributed as dist

            gathered = [None] * self.trainer.world_size
            dist.all_gather_object(gathered, ev.records)
            # the DistributedSampler pads the last shard with repeated samples: one record per
            # dataset index (every dcpi dataset puts "index" in its test samples)
            unique = {}
            for r in (r for part in gathered for r in part):
                unique.setdefault(r.index, r)
            ev.records = [unique[i] for i in sorted(unique)]
        results = ev.compute()
        self.test_results = results
        for region, metrics in results.get("regions", {}).items():
            for k, v in metrics.items():
                if isinstance(v, (int, float)):
                    self.log(f"test/{region}/{k}", float(v), rank_zero_only=True)
        out_dir = self.trainer.log_dir or self.trainer.default_root_dir  # a broadcast under DDP: every rank
        if self.trainer.is_global_zero:
            print(format_report(results))
            if not self.trainer.fast_dev_run:  # a smoke run prints the table but writes no reports
                paths = ev.write(out_dir, results)
                print("reports:", ", ".join(str(p) for p in paths.values()))

    def predict_step(self, batch: Any, batch_idx: int) -> Tensor:
        image = batch["image"] if isinstance(batch, dict) else batch
        return self(image)

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self) -> Any:
        from dcpi.optim import cosine_restarts

        hp = self.hparams
        groups = [
            {"params": [p for p in self.depth_net.parameters() if p.requires_grad], "lr": hp.lr, "name": "depth"},
            {"params": [p for p in self.pose_net.parameters() if p.requires_grad],
             "lr": hp.pose_lr if hp.pose_lr is not None else hp.lr, "name": "pose"},
        ]
        if hp.bsca and self.flow_net is not None:
            fp = [p for p in self.flow_net.parameters() if p.requires_grad]
            if fp:
                groups.append({"params": fp, "lr": hp.flow_lr if hp.flow_lr is not None else hp.lr, "name": "flow"})
        opt = torch.optim.AdamW(groups, lr=hp.lr, weight_decay=hp.weight_decay)
        # 31-epoch cosine cycles, decay 0.9; each group anneals to its own absolute floor
        floors = [hp.pose_lr_min if g["name"] == "pose" and hp.pose_lr_min is not None else hp.lr_min
                  for g in groups]
        sched = cosine_restarts(opt, floors, hp.lr_cycle_epochs, hp.lr_cycle_decay)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch", "frequency": 1}}

    # ------------------------------------------------------------------ logging
    def _log_images(self, batch: dict[str, Any], out: dict[str, Any]) -> None:
        logger = self.logger
        exp = getattr(logger, "experiment", None)
        if exp is None or not hasattr(exp, "add_image"):
            return
        from torchvision.utils import flow_to_image

        step = self.global_step
        ti = self.frame_ids.index(0)
        exp.add_image("train/target", batch["frames"][0, ti].detach().float().clamp(0, 1), step)
        maps = out["maps"]
        depth = maps["depth"][0].detach().float()
        disp = 1.0 / depth
        exp.add_image("train/disparity", (disp / disp.max().clamp_min(1e-6)).clamp(0, 1), step)
        if "depth_geo" in maps:
            dg = maps["depth_geo"][0].float()
            exp.add_image("train/depth_geo_disp", ((1.0 / dg.clamp_min(1e-3)) / disp.max().clamp_min(1e-6)).clamp(0, 1), step)
        for key in ("flow_opt", "flow_rigid"):
            if key in maps:
                exp.add_image(f"train/{key}", flow_to_image(maps[key][:1].float())[0], step)
        for name, m in out["masks"].items():
            exp.add_image(f"train/mask_{name}", m[0].float(), step)
