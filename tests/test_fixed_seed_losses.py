"""Behaviour is unchanged by refactoring (issue #16): a fixed-seed synthetic ``fast_dev_run``
(2 training steps of batch 1 with CGDC, DPC and BSCA on, 2 validation and 2 test batches, on
the session's tiny synthetic set of ``tests/conftest.py``) gives the losses,
validation metrics and test metrics stored in ``tests/data/fixed_seed_losses.json``, within 1e-5
relative.

The stored values were written by the code at commit c93a79c (before the #16 refactoring):
``PYTHONPATH=<worktree> python tests/test_fixed_seed_losses.py --write`` run in a worktree of that
commit (``git worktree add /tmp/ref16 c93a79c``, with this file and ``tests/conftest.py`` copied in). If a change
is *meant* to change the numbers, rewrite the file and say why in the commit message.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from tests.conftest import TINY_SYNTHETIC, make_tiny_synthetic

STORED = Path(__file__).resolve().parent / "data" / "fixed_seed_losses.json"
REL = 1e-5
#: values whose definition changed on purpose since c93a79c, with the tolerance they now meet
CHANGED = {
    # validation goes through dcpi.eval's evaluator (issue #16): numpy's median (the mean of the two
    # middle values, as in the test protocols) instead of torch's (the lower one): 2.7e-5 relative
    "val/abs_rel": 1e-4,
}


def _model():
    """ResNet18 from scratch, PoseNet, DIS + refiner (the synthetic config's networks), with the
    CPG stream and DPC on from the first step."""
    from dcpi.models import DISFlowNet, PoseNet, ResNet18DepthNet
    from dcpi.module import DCPIDepth

    nets = dict(depth_net=ResNet18DepthNet(), pose_net=PoseNet(), flow_net=DISFlowNet(refine=True))
    try:  # the #16 layout: typed dataclasses
        from dcpi.optim import CPGSchedule
    except ImportError:  # the reference (c93a79c): flat arguments
        return DCPIDepth(**nets, cpg_warmup_epochs=0, dpc_start_epoch=0, log_images_every_n_steps=0)
    return DCPIDepth(**nets, schedule=CPGSchedule(cpg_warmup_epochs=0, dpc_start_epoch=0))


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


def test_fixed_seed_fast_dev_run_gives_the_stored_losses(tiny_synthetic):
    stored = json.loads(STORED.read_text())
    assert stored["set"] == TINY_SYNTHETIC
    got = run(tiny_synthetic)
    want = stored["values"]
    assert sorted(got) == sorted(want), (sorted(set(got) ^ set(want)))
    bad = {k: (got[k], w) for k, w in want.items()
           if not math.isclose(got[k], w, rel_tol=CHANGED.get(k, REL), abs_tol=1e-12)}
    assert not bad, f"losses changed (got, stored): {bad}"
    # the run exercises every CPG term (a zero here would make the comparison vacuous)
    for term in ("photometric", "cgdc", "dpc", "bsca"):
        assert want[f"train/{term}@1"] > 0, term


if __name__ == "__main__":  # python tests/test_fixed_seed_losses.py --write
    import tempfile

    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_fixed_seed_losses.py --write")
    with tempfile.TemporaryDirectory() as tmp:
        values = run(make_tiny_synthetic(Path(tmp) / "set"))
    STORED.parent.mkdir(parents=True, exist_ok=True)
    STORED.write_text(json.dumps({"set": TINY_SYNTHETIC, "values": values}, indent=1) + "\n")
    print(f"wrote {len(values)} values to {STORED}")
