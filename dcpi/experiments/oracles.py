"""Oracles: the synthetic set's GT flow and GT pose in place of the FlowNet and the PoseNet.

They separate what the CPG losses (eqs. 7, 15) can do from what a given prior or pose lets them
do. Neither has parameters; :class:`OracleFeed` hands them each training batch's GT before the
step and takes it back after it, so nothing can use a stale batch's GT (they raise instead).
"""
from __future__ import annotations

import lightning as L
import torch

from dcpi.models.flow import FlowNet
from dcpi.models.pose import PoseNet


def pair_indices(batch: dict) -> tuple[int, int]:
    """The positions of the target and of the CPG pair's source (t + stride) in a batch's
    ``frames`` (its ``frame_ids`` are the offsets: the model's ids times the stride)."""
    ids = [int(i) for i in batch["frame_ids"][0].tolist()]
    return ids.index(0), ids.index(min(i for i in ids if i > 0))


class OracleFlow(FlowNet):
    """The GT flow F_{t->t+1} of the current batch as the FlowNet's output. A config selects it as
    ``model.init_args.flow_net: {class_path: dcpi.experiments.oracles.OracleFlow}``; BSCA has
    nothing to train in it."""

    def __init__(self) -> None:
        super().__init__(trainable=False)
        self.flow: torch.Tensor | None = None

    def _flow(self, img_t: torch.Tensor, img_s: torch.Tensor) -> torch.Tensor:
        f = self.flow
        if f is None or f.shape[0] != img_t.shape[0] or f.shape[-2:] != img_t.shape[-2:]:
            raise RuntimeError("OracleFlow: no GT flow for this batch (the batch needs 'flow_gt', fed by OracleFeed)")
        return f.to(img_t)


class OraclePose(torch.nn.Module):
    """The GT pose ``T_{t->s}`` of the current batch in place of the PoseNet, its translation
    times ``scale``: the DepthNet it trains with keeps the scale it learnt with the PoseNet
    (:func:`posenet_scale`), so the pose is the only thing that changes."""

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = float(scale)
        self.poses: torch.Tensor | None = None
        self.frame_ids: list[int] | None = None

    def pose(self, img_t: torch.Tensor, img_s: torch.Tensor, frame_id: int) -> torch.Tensor:
        P, ids = self.poses, self.frame_ids or []
        if P is None or P.shape[0] != img_t.shape[0] or frame_id not in ids:
            raise RuntimeError(f"OraclePose: no GT pose of frame {frame_id} for this batch (the batch needs 'poses_gt')")
        T = P[:, ids.index(frame_id)].to(img_t).clone()
        T[:, :3, 3] *= self.scale
        return T

    def feed(self, batch: dict, n: int | None = None) -> None:
        """Take the GT poses of ``batch`` (its first ``n`` samples)."""
        if "poses_gt" not in batch:
            raise RuntimeError("OraclePose: the batch has no 'poses_gt' (the synthetic set at stride 1 has them)")
        self.poses = batch["poses_gt"][:n]
        self.frame_ids = [int(i) for i in batch["frame_ids"][0].tolist()]


class OracleFeed(L.Callback):
    """Hands each training batch's ``flow_gt`` to an :class:`OracleFlow` and its ``poses_gt`` to an
    :class:`OraclePose` before the step, and takes them back after it."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if isinstance(pl_module.flow_net, OracleFlow):
            if "flow_gt" not in batch:
                raise RuntimeError("OracleFlow: the training batch has no 'flow_gt' (the synthetic set has it)")
            pl_module.flow_net.flow = batch["flow_gt"]
        if isinstance(pl_module.pose_net, OraclePose):
            pl_module.pose_net.feed(batch)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if isinstance(pl_module.flow_net, OracleFlow):
            pl_module.flow_net.flow = None
        if isinstance(pl_module.pose_net, OraclePose):
            pl_module.pose_net.poses = None


def uses_oracle(model: torch.nn.Module) -> bool:
    """Whether ``model``'s FlowNet or PoseNet is an oracle (its trainer then needs :class:`OracleFeed`)."""
    return isinstance(getattr(model, "flow_net", None), OracleFlow) or isinstance(getattr(model, "pose_net", None),
                                                                                  OraclePose)


@torch.no_grad()
def posenet_scale(pose_net: PoseNet, loader, max_batches: int = 10) -> float:
    """The scale a trained PoseNet has chosen: the median over the first ``max_batches`` batches
    of ``loader`` of ``|t| / |t_gt|`` for the pair (t, t+1)."""
    was = pose_net.training
    pose_net.eval()
    ratios: list[float] = []
    for i, batch in enumerate(loader):
        if i >= max_batches:
            break
        ti, si = pair_indices(batch)
        t = pose_net.pose(batch["frames"][:, ti], batch["frames"][:, si], 1)[:, :3, 3]
        ratios += (t.norm(dim=-1) / batch["pose_gt"][:, :3, 3].norm(dim=-1).clamp_min(1e-12)).tolist()
    pose_net.train(was)
    if not ratios:
        raise ValueError("posenet_scale: no batch")
    return float(torch.tensor(ratios).median())
