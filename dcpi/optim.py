"""Optimisation helpers: cosine annealing with warm restarts and a floor per parameter group.

The paper anneals 1e-4 -> 5e-6 over 31-epoch cycles with a 0.9 decay per cycle; the official
release anneals its pose optimizer to 1e-5 instead (its depth optimizer to 5e-6). timm's
``CosineLRScheduler`` takes one absolute ``lr_min`` for every group, so the schedule is written
here as a pure function of the epoch, with timm's formula (``cycle_mul=1``, ``k_decay=1``, no
warm-up), and driven by ``torch.optim.lr_scheduler.LambdaLR`` with one factor per group. A test
checks it against timm for a shared floor.

:class:`OptimConfig` holds the optimiser and schedule settings of ``DCPIDepth`` (its ``optim``
argument).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from dcpi._checks import NON_NEGATIVE, POSITIVE, check_field_types, check_ranges


def cosine_restarts_lr(epoch: int, lr_max: float, lr_min: float, cycle_epochs: int, cycle_decay: float) -> float:
    """The learning rate at a 0-based ``epoch``: in cycle ``i = epoch // cycle_epochs`` it falls
    from ``lr_max * cycle_decay**i`` to ``lr_min`` along a half cosine."""
    if cycle_epochs < 1:
        raise ValueError(f"lr_cycle_epochs must be >= 1, got {cycle_epochs}")
    i, t = divmod(int(epoch), int(cycle_epochs))
    peak = lr_max * cycle_decay**i
    return lr_min + 0.5 * (peak - lr_min) * (1.0 + math.cos(math.pi * t / cycle_epochs))


def cosine_restarts(optimizer: torch.optim.Optimizer, lr_min: Sequence[float], cycle_epochs: int,
                    cycle_decay: float) -> torch.optim.lr_scheduler.LambdaLR:
    """A per-epoch ``LambdaLR`` applying :func:`cosine_restarts_lr` to each group, with that
    group's own floor ``lr_min[g]`` (absolute, not scaled by the group's lr)."""
    groups = optimizer.param_groups
    if len(lr_min) != len(groups):
        raise ValueError(f"{len(lr_min)} lr floors for {len(groups)} parameter groups")

    def factor(base: float, floor: float):
        return lambda e: cosine_restarts_lr(e, base, floor, cycle_epochs, cycle_decay) / base

    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, [factor(g["lr"], m) for g, m in zip(groups, lr_min, strict=True)])


@dataclass
class OptimConfig:
    """AdamW and its learning-rate schedule (paper Sect. IV-B; defaults are the paper's).

    Args:
        lr: learning rate of the DepthNet group (paper: 1e-4).
        pose_lr: learning rate of the PoseNet group; ``None`` = ``lr``.
        flow_lr: learning rate of the FlowNet group (trained by BSCA only); ``None`` = ``lr``.
        weight_decay: AdamW weight decay (paper: 1e-2).
        lr_min: the absolute floor of the cosine annealing (paper: 5e-6), the same for every group
            (it does not scale with a group's lr).
        pose_lr_min: the pose group's floor (the release: 1e-5); ``None`` = ``lr_min``.
        lr_cycle_epochs: epochs of one cosine cycle before a warm restart (paper: 31).
        lr_cycle_decay: factor of each restart's peak (paper: 0.9).
    """

    lr: float = 1e-4
    pose_lr: float | None = None
    flow_lr: float | None = None
    weight_decay: float = 1e-2
    lr_min: float = 5e-6
    pose_lr_min: float | None = None
    lr_cycle_epochs: int = 31
    lr_cycle_decay: float = 0.9

    def __post_init__(self) -> None:
        check_field_types(self)
        check_ranges(self, {"lr": POSITIVE, "pose_lr": POSITIVE, "flow_lr": POSITIVE, "weight_decay": NON_NEGATIVE,
                            "lr_min": NON_NEGATIVE, "pose_lr_min": NON_NEGATIVE, "lr_cycle_epochs": POSITIVE,
                            "lr_cycle_decay": (0.0, 1.0, False, True)})

    def configure(self, params: dict[str, list[torch.nn.Parameter]]) -> dict[str, Any]:
        """Lightning's ``configure_optimizers`` result for the parameter groups ``params``
        (``depth``, ``pose``, optionally ``flow``; empty groups other than depth/pose are dropped):
        AdamW with one lr per group, annealed per epoch to each group's floor."""
        lrs = {"depth": self.lr, "pose": self.lr if self.pose_lr is None else self.pose_lr,
               "flow": self.lr if self.flow_lr is None else self.flow_lr}
        groups = [{"params": ps, "lr": lrs[name], "name": name} for name, ps in params.items()
                  if ps or name in ("depth", "pose")]
        opt = torch.optim.AdamW(groups, lr=self.lr, weight_decay=self.weight_decay)
        floors = [self.pose_lr_min if g["name"] == "pose" and self.pose_lr_min is not None else self.lr_min
                  for g in groups]
        sched = cosine_restarts(opt, floors, self.lr_cycle_epochs, self.lr_cycle_decay)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch", "frequency": 1}}

