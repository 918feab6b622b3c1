"""The shipped correspondence prior (issue #36, item 6): ``configs/model/flow-synthetic.yaml`` loads
``weights/flow-synthetic-64x224.pt`` strictly, the file is the one ``weights/README.md`` records
(size, SHA-256), and on a small synthetic set generated here with a seed that no run used (not the
flow set's 100, not the depth set's 0) its static end-point error is what the README records for
the validation scenes within a margin (1.5x), and its mean below OpenCV DIS's on the same pairs."""
from __future__ import annotations

import hashlib
import re
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "model" / "flow-synthetic.yaml"
README = ROOT / "weights" / "README.md"


def _spec() -> dict:
    spec = yaml.safe_load(CONFIG.read_text())
    spec["init_args"]["weights_path"] = str(ROOT / spec["init_args"]["weights_path"])
    return spec


def _recorded(name: str) -> dict:
    """The README's line for ``name``: ``| name | bytes | sha256 | static EPE mean / median |``."""
    for line in README.read_text().splitlines():
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == name:
            epe = re.findall(r"[0-9.]+", cells[3])
            return {"bytes": int(cells[1]), "sha256": cells[2], "epe_mean": float(epe[0]), "epe_median": float(epe[1])}
    raise AssertionError(f"{README} has no row for {name}")


def test_the_shipped_prior_is_the_recorded_file_and_loads_strictly():
    from dcpi.flow.nets import build_flow_net

    path = Path(_spec()["init_args"]["weights_path"])
    rec = _recorded(path.name)
    data = path.read_bytes()
    assert len(data) == rec["bytes"] <= 10 * 2 ** 20
    assert hashlib.sha256(data).hexdigest() == rec["sha256"]
    net = build_flow_net(_spec())
    assert net.load_report.clean and not net.trainable  # frozen until a depth job's BSCA unfreezes it


def test_the_shipped_prior_beats_dis_on_a_freshly_generated_set(tmp_path):
    from dcpi.data import synthetic
    from dcpi.flow.data import read_pair
    from dcpi.flow.nets import build_flow_net
    from dcpi.flow.sources import synthetic_pairs
    from dcpi.models import create_flow_net

    root = synthetic.generate(tmp_path / "fresh", scenes=1, val_scenes=0, test_scenes=0, frames=9, height=64, width=224,
                              seed=4242, texture_contrast=3.0, progress=False, purpose="flow")
    pairs = [read_pair(p) for p in synthetic_pairs(root, ["train_000"])]
    batch = {k: torch.stack([p[k] for p in pairs]) for k in ("img_t", "img_s", "flow_gt", "valid", "dynamic")}
    static = batch["valid"] & ~batch["dynamic"]
    net, dis = build_flow_net(_spec()).eval(), create_flow_net("opencv_dis", refine=False).eval()
    with torch.no_grad():
        epe = {name: (f(batch["img_t"], batch["img_s"]) - batch["flow_gt"]).norm(dim=1, keepdim=True)[static]
               for name, f in (("prior", net), ("dis", dis))}
    rec = _recorded(Path(_spec()["init_args"]["weights_path"]).name)
    mean, median = float(epe["prior"].mean()), float(epe["prior"].median())
    assert static.sum() > 10_000
    assert mean < 1.5 * rec["epe_mean"] and median < 1.5 * rec["epe_median"], (mean, median, rec)
    # measured 2026-12-24: prior 1.25 / 0.75 px, DIS 2.32 / 0.87 px (mean / median, 95,732 static pixels)
    assert mean < float(epe["dis"].mean()), (mean, float(epe["dis"].mean()))
