"""When the CPG losses come on (the official release's schedule): :class:`CPGSchedule` (``DCPIDepth``'s
``schedule`` argument; YAML ``model.init_args.schedule``) and the rule it applies.

The CPG losses (L_c eq. 7, L_d eq. 15, L_b eq. 16) are off during the first ``cpg_warmup_epochs``
(1 in the release); DPC (eq. 15) comes on "after 2/3 of the epochs" (the paper), at the first epoch
``e > fraction * max_epochs`` in the release (epoch 21 of 30, 7 of 10, 61 of 90), which we follow.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from dcpi._checks import NON_NEGATIVE, UNIT, check_field_types, check_ranges


def dpc_start_epoch(max_epochs: int | None, dpc_start_fraction: float = 2.0 / 3.0,
                    start_epoch: int | None = None) -> int:
    """The first 0-based epoch with DPC (eq. 15) on: the first ``e > dpc_start_fraction * max_epochs``.
    ``start_epoch`` overrides the rule; ``max_epochs=None`` (step-based runs) gives 0."""
    if start_epoch is not None:
        if start_epoch < 0:
            raise ValueError(f"dpc_start_epoch must be >= 0, got {start_epoch}")
        return int(start_epoch)
    if max_epochs is None or max_epochs < 0:
        return 0
    return math.floor(dpc_start_fraction * max_epochs) + 1


def cpg_schedule(epoch: int, max_epochs: int | None, warmup_epochs: int = 1,
                 dpc_start_fraction: float = 2.0 / 3.0, start_epoch: int | None = None) -> tuple[bool, bool]:
    """(cpg_on, dpc_on) for a 0-based ``epoch``: CPG losses (L_c, L_d, L_b) are off during the
    first ``warmup_epochs``; DPC comes on from :func:`dpc_start_epoch`."""
    cpg_on = epoch >= warmup_epochs
    return cpg_on, cpg_on and epoch >= dpc_start_epoch(max_epochs, dpc_start_fraction, start_epoch)


@dataclass
class CPGSchedule:
    """When the CPG losses come on (the official release's schedule).

    Args:
        cpg_warmup_epochs: CGDC, DPC and BSCA are off for this many epochs (the release: 1).
        dpc_start_fraction: DPC starts at the first epoch ``e > fraction * max_epochs`` (the
            release: epoch 21 of 30).
        dpc_start_epoch: an explicit first (0-based) DPC epoch; overrides the fraction.
    """

    cpg_warmup_epochs: int = 1
    dpc_start_fraction: float = 2.0 / 3.0
    dpc_start_epoch: int | None = None

    def __post_init__(self) -> None:
        check_field_types(self)
        check_ranges(self, {"cpg_warmup_epochs": NON_NEGATIVE, "dpc_start_fraction": UNIT,
                            "dpc_start_epoch": NON_NEGATIVE})

    def __call__(self, epoch: int, max_epochs: int | None) -> tuple[bool, bool]:
        """(cpg_on, dpc_on) at a 0-based ``epoch`` of a run of ``max_epochs``."""
        return cpg_schedule(epoch, max_epochs, self.cpg_warmup_epochs, self.dpc_start_fraction, self.dpc_start_epoch)
