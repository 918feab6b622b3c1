"""A fixed-seed synthetic ``fast_dev_run`` against stored golden values: 2 training steps of batch 1
with CGDC, DPC and BSCA on, 2 validation and 2 test batches, on the session's tiny synthetic set of
``tests/conftest.py``; the losses, validation metrics and test metrics must match
``tests/data/fixed_seed_golden.json`` within the tolerances below.

How the golden file was made: ``python -m tests.test_fixed_seed_losses --write --store`` at commit
4b5b455 (the code before issue 37 item 6; its values were those of c93a79c bit for bit on this CPU,
except ``val/abs_rel``, which issue #16's median changed by 2.7e-5), on an AMD EPYC (AVX2), torch 2.14.1, 2 threads, the fused C++
photometric kernel; the file's ``made`` field records this.

Tolerance: float32 rounding differs between CPUs (the networks' convolutions, ``grid_sample``), between
the fused kernel and the torch reference of eq. (2) and with the order of a gradient's sum. The first
step's values (``train/*@0``) come before any update: ``REL`` (1e-5) relative. Everything after the
first AdamW step (``train/*@1``, ``val/*``, ``test/*``): ``AFTER_STEP_REL`` (1e-2). AdamW divides each
gradient entry by its own magnitude, so entries near zero, whose sign rounding decides, move their
parameters by a full learning rate: measured on the golden CPU, the fused kernel and the torch
reference (gradients within ~1e-6 of each other) give second-step losses 2.6e-3 apart and
validation values up to 7.5e-4 apart, while the first step's are equal. If a change is *meant* to
change the numbers, rewrite the golden file and say why in the commit message.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from tests.conftest import TINY_SYNTHETIC, make_tiny_synthetic

GOLDEN = Path(__file__).resolve().parent / "data" / "fixed_seed_golden.json"
REL = 1e-5
AFTER_STEP_REL = 1e-2
#: values whose definition changed on purpose, with the tolerance they meet (none at present: the golden
#: file was written after the last such change, issue #16's median in validation)
CHANGED: dict[str, float] = {}


def _model():
    """ResNet18 from scratch, PoseNet, DIS + refiner (the synthetic config's networks), with the
    CPG stream and DPC on from the first step, and c93a79c's defaults: the paper's routing and the
    mean over valid pixels (today's defaults are the release's routing and Monodepth2's mean over
    all pixels, issue #14)."""
    from dcpi.losses import CPGSchedule, LossConfig
    from dcpi.models import DISFlowNet, PoseNet, ResNet18DepthNet
    from dcpi.module import DCPIDepth

    nets = dict(depth_net=ResNet18DepthNet(), pose_net=PoseNet(), flow_net=DISFlowNet(refine=True))
    loss = LossConfig(cgdc_grad=["depth", "pose"], dpc_grad=["depth", "pose"], bsca_grad=["depth", "pose", "flow"],
                      photometric_mean="valid")
    return DCPIDepth(**nets, loss=loss, schedule=CPGSchedule(cpg_warmup_epochs=0, dpc_start_epoch=0))


def run(root: str | Path) -> dict[str, float]:
    """The losses of the fixed-seed run: ``train/<term>@<step>``, ``val/<term>``, ``test/...``."""
    import lightning as L
    import torch

    from dcpi.data import SyntheticDataModule

    class Record(L.Callback):
        def __init__(self) -> None:
            self.values: dict[str, float] = {}

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            for k, v in trainer.callback_metrics.items():
                if k.startswith("train/") and k.endswith("_step"):
                    self.values[f"{k.removesuffix('_step')}@{batch_idx}"] = float(v)

        def on_validation_epoch_end(self, trainer, pl_module) -> None:
            for k, v in trainer.callback_metrics.items():
                if k.startswith("val/") and not k.endswith("_step"):
                    self.values[k.removesuffix("_epoch")] = float(v)

    torch.set_num_threads(2)  # the stored values were written with 2 threads
    L.seed_everything(0, workers=True)
    dm = SyntheticDataModule(str(root), batch_size=1, num_workers=0)
    model = _model()
    rec = Record()
    kw = dict(fast_dev_run=2, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
              enable_progress_bar=False, enable_model_summary=False, callbacks=[rec])
    trainer = L.Trainer(**kw)
    trainer.fit(model, dm)
    values = dict(rec.values)
    for k, v in L.Trainer(**kw).test(model, dm, verbose=False)[0].items():
        values[k] = float(v)
    return dict(sorted(values.items()))


def differences(got: dict[str, float], want: dict[str, float]) -> dict:
    """Keys missing on either side, and values outside their tolerance (module docstring)."""
    if sorted(got) != sorted(want):
        return {"keys": sorted(set(got) ^ set(want))}
    return {k: (got[k], w) for k, w in want.items() if not math.isclose(got[k], w, rel_tol=tolerance(k), abs_tol=1e-12)}


def tolerance(key: str) -> float:
    """``REL`` before the first optimiser step, ``AFTER_STEP_REL`` after it (``CHANGED``'s where larger)."""
    return max(REL if key.endswith("@0") else AFTER_STEP_REL, CHANGED.get(key, 0.0))


def golden() -> dict:
    return json.loads(GOLDEN.read_text())


def test_fixed_seed_fast_dev_run_gives_the_golden_losses(tiny_synthetic):
    ref = golden()
    assert ref["set"] == TINY_SYNTHETIC
    # the run exercises every CPG term (a zero here would make the comparison vacuous)
    for term in ("photometric", "cgdc", "dpc", "bsca"):
        assert ref["values"][f"train/{term}@1"] > 0, term
    diff = differences(run(tiny_synthetic), ref["values"])
    assert not diff, f"losses changed (got, golden): {diff}"


def test_the_differences_are_caught():
    stored = golden()["values"]
    assert not differences(stored, stored)
    for key, tol in (("train/cgdc@0", REL), ("train/cgdc@1", AFTER_STEP_REL), ("val/dpc", AFTER_STEP_REL)):
        moved = dict(stored, **{key: stored[key] * (1 + 2 * tol)})
        assert list(differences(moved, stored)) == [key]
        near = dict(stored, **{key: stored[key] * (1 + tol / 2)})
        assert not differences(near, stored)
    assert differences({k: v for k, v in stored.items() if k != "test/all/abs_rel"}, stored) == {"keys": ["test/all/abs_rel"]}


if __name__ == "__main__":  # python -m tests.test_fixed_seed_losses --write [--store]
    import tempfile

    from tests.test_loss_equality import made

    if "--write" not in sys.argv:
        sys.exit("usage: python -m tests.test_fixed_seed_losses --write [--store]")
    with tempfile.TemporaryDirectory() as tmp:
        values = run(make_tiny_synthetic(Path(tmp) / "set"))
    info = dict(made(), command="python -m tests.test_fixed_seed_losses --write --store")
    data = {"made": info, "set": TINY_SYNTHETIC, "values": values}
    text = json.dumps(data, indent=1) + "\n"
    if "--store" in sys.argv:
        GOLDEN.write_text(text)
        print(f"wrote {len(values)} values to {GOLDEN}: {info}")
    else:
        print(text)
