"""Optimisation helpers: cosine annealing with warm restarts and a floor per parameter group.

The paper anneals 1e-4 -> 5e-6 over 31-epoch cycles with a 0.9 decay per cycle; the official
release anneals its pose optimizer to 1e-5 instead (its depth optimizer to 5e-6). timm's
``CosineLRScheduler`` takes one absolute ``lr_min`` for every group, so the schedule is written
here as a pure function of the epoch, with timm's formula (``cycle_mul=1``, ``k_decay=1``, no
warm-up), and driven by ``torch.optim.lr_scheduler.LambdaLR`` with one factor per group. A test
checks it against timm for a shared floor.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch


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
        optimizer, [factor(g["lr"], m) for g, m in zip(groups, lr_min)])
