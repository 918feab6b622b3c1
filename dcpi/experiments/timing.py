"""Timing for the benchmarks: calls timed interleaved in rounds, and ratios paired by round.

``benchmarks/speed.py`` (the training step against its networks-only floor) and
``benchmarks/flow_prior.py`` (the prior's forward against the same floor) time their calls in
rounds, one call of each per round with the order rotated by one each round, so that a drift of the
machine's speed affects all alike; a ratio is then the median over rounds of each round's own
ratio, with a 95 % bootstrap interval over the rounds.
"""
from __future__ import annotations

import random
import statistics
import time
from collections.abc import Callable

try:
    import resource
except ImportError:  # not on Windows: no fault counts
    resource = None  # type: ignore[assignment]

__all__ = ["minor_faults", "interleaved", "paired_ratio", "verdict"]


def minor_faults() -> int:
    """The process's minor page faults so far (0 where the platform does not count them)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt if resource is not None else 0


def interleaved(fns: dict, iters: int, warmup: int = 2, rounds: dict | None = None, faults: dict | None = None,
                clock: Callable[[], float] = time.perf_counter) -> dict:
    """Median seconds per call of each function, timed in rounds (one call of each per round, the
    order rotated by one each round) after ``warmup`` untimed rounds. ``rounds``, if given,
    receives every round's seconds; ``faults`` the median minor page faults per call of each
    function (0 where not counted); ``clock``: wall time (default) or e.g. ``time.process_time``."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    ts: dict = {k: [] for k in fns}
    pf: dict = {k: [] for k in fns}
    keys = list(fns)
    for r in range(iters):
        for k in keys[r % len(keys):] + keys[:r % len(keys)]:
            f0 = minor_faults()
            t = clock()
            fns[k]()
            ts[k].append(clock() - t)
            pf[k].append(minor_faults() - f0)
    if rounds is not None:
        rounds.update(ts)
    if faults is not None:
        faults.update({k: statistics.median(v) for k, v in pf.items()})
    return {k: statistics.median(v) for k, v in ts.items()}


def paired_ratio(num: list[float], den: list[float], n_boot: int = 4000, seed: int = 0) -> tuple[float, float, float]:
    """(median, lo, hi): the median over rounds of ``num[i] / den[i]`` and its 95% percentile
    bootstrap interval (rounds resampled with replacement). Pairing by round removes the drift of
    the machine's speed that both calls of a round share."""
    if len(num) != len(den) or not num:
        raise ValueError(f"paired_ratio needs rounds of equal, nonzero count, got {len(num)} and {len(den)}")
    ratios = [a / b for a, b in zip(num, den, strict=True)]
    rng = random.Random(seed)
    boots = sorted(statistics.median(rng.choices(ratios, k=len(ratios))) for _ in range(n_boot))
    return statistics.median(ratios), boots[int(0.025 * n_boot)], boots[int(0.975 * n_boot) - 1]


def verdict(lo: float, hi: float, goal: float) -> str:
    """Whether an interval shows a ratio at most ``goal``: "met" (below it), "not met" (above it)
    or "undecided" (it contains the goal)."""
    return "met" if hi <= goal else "not met" if lo > goal else "undecided"
