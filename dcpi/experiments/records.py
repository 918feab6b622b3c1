"""Records of finished units of an experiment: their cache keys, atomic writes, budgets.

A unit's key is a hash of everything its result depends on: its resolved configuration (what the
CLI would build) and the data's ``meta.json`` (:func:`data_fingerprint`). A record is reused only
under the same key; a changed default changes the resolved config and so the key, and the unit is
run again (no frozen copies of old defaults keep old keys valid).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path


def config_key(cfg: dict) -> str:
    """A short stable hash of a JSON-able configuration (key order does not matter)."""
    return hashlib.sha1(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:16]


def data_fingerprint(root: str | Path) -> str:
    """A hash of the data set's ``meta.json`` (the generator's parameters of a synthetic set)."""
    meta = Path(root) / "meta.json"
    if not meta.is_file():
        raise FileNotFoundError(f"{meta} not found: a cache key needs the data's meta.json (generate the synthetic "
                                f"set first: python -m dcpi.data.synthetic --out {root})")
    return hashlib.sha1(meta.read_bytes()).hexdigest()[:12]


def write_json(path: Path, obj: dict) -> None:
    """Write atomically (a run killed mid-write leaves no half file that would count as done)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=float))
    os.replace(tmp, path)


def load_done(path: Path, key: str) -> dict | None:
    """A finished unit's record, if one was written at ``path`` under the same key."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON record ({e}); remove it to rerun the unit") from e
    return rec if rec.get("key") == key else None


def epochs_for(steps: int, per_epoch: int) -> int:
    """The epochs that ``steps`` optimizer steps span when an epoch is ``per_epoch`` batches."""
    return -(-int(steps) // max(1, int(per_epoch)))


class Budget:
    """A wall-clock budget in minutes (``None``: unlimited), checked between units of work."""

    def __init__(self, minutes: float | None) -> None:
        self.minutes, self.t0 = minutes, time.perf_counter()

    def exhausted(self) -> bool:
        return self.minutes is not None and (time.perf_counter() - self.t0) / 60.0 >= self.minutes

    def remaining(self) -> float | None:
        """Minutes left (``None``: no budget)."""
        return None if self.minutes is None else max(0.0, self.minutes - (time.perf_counter() - self.t0) / 60.0)
