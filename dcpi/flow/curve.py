"""The flow job's learning curve: after each validation, its EPE and Fl as a row of a CSV file and
a PNG plot (issue #36: a pretraining run leaves its curve)."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import lightning as L

from dcpi.vis import write_curve

__all__ = ["FlowCurve", "FLOW_SERIES"]

#: the plotted series: (key, label, BGR colour)
FLOW_SERIES = (("epe_static", "static EPE", (200, 60, 0)), ("epe_all", "all EPE", (0, 120, 220)),
               ("epe_dynamic", "dynamic EPE", (0, 0, 200)))


class FlowCurve(L.Callback):
    """After each validation (not the sanity check) append ``step`` and the logged ``val/*`` metrics
    (``val/`` dropped; pixel counts left out) to ``<dirpath>/<name>.csv`` and redraw ``<name>.png``
    (EPE in px, clipped at ``y_max``). ``dirpath`` None: the trainer's ``log_dir`` (else its
    ``default_root_dir``). A resumed run keeps the rows of the file before its own step and replaces
    the later ones, so the file always describes one run's history.

    Args:
        dirpath: the folder of the curve files.
        name: their stem.
        y_max: the plot's top (px).
    """

    def __init__(self, dirpath: str | None = None, name: str = "flow_curve", y_max: float = 5.0) -> None:
        if not name or "/" in name:
            raise ValueError(f"FlowCurve: name must be a file stem, got {name!r}")
        if not y_max > 0:
            raise ValueError(f"FlowCurve: y_max must be > 0, got {y_max}")
        self.dirpath, self.name, self.y_max = dirpath, name, float(y_max)

    def path(self, trainer: L.Trainer) -> Path:
        root = self.dirpath or trainer.log_dir or trainer.default_root_dir
        return Path(root) / self.name

    @staticmethod
    def read(csv_path: Path) -> list[dict]:
        """The rows of a curve file (numbers as floats, ``step`` as int); [] when there is none."""
        if not csv_path.is_file():
            return []
        with open(csv_path, newline="") as f:
            rows = []
            for r in csv.DictReader(f):
                try:
                    row = {k: float(v) for k, v in r.items() if v not in ("", None)}
                except ValueError as e:
                    raise ValueError(f"FlowCurve: {csv_path} is not a curve file ({e})") from e
                row["step"] = int(row["step"])
                rows.append(row)
            return rows

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        row: dict = {"step": int(trainer.global_step)}
        for k, v in trainer.callback_metrics.items():
            if k.startswith("val/") and not k.startswith("val/pixels") and k != "val/epe":
                value = float(v)
                if math.isfinite(value):
                    row[k.removeprefix("val/")] = value
        if len(row) == 1:
            return
        path = self.path(trainer)
        rows = [r for r in self.read(path.with_suffix(".csv")) if r["step"] < row["step"]] + [row]
        write_curve(rows, path, series=FLOW_SERIES, y_max=self.y_max, what="validation EPE (px)")
