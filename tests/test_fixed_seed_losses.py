"""Behaviour is unchanged by refactoring (issue #16): a fixed-seed synthetic ``fast_dev_run``
(2 training steps of batch 1 with CGDC, DPC and BSCA on, 2 validation and 2 test batches, on
the session's tiny synthetic set of ``tests/conftest.py``) gives the losses, validation metrics
and test metrics of the code at commit c93a79c (before the #16 refactoring), within 1e-5
relative.

The reference run is made live, on this CPU, by c93a79c's own ``dcpi`` (``tests/reference.py``:
unpacked from git and run in a subprocess), since float32 rounding differs between CPUs by about
this much. Without git history the stored values of ``tests/data/fixed_seed_losses.json`` are
used, one set per CPU they were written on; the run must equal one of them. Add this CPU's with
``git worktree add /tmp/ref16 c93a79c`` and
``PYTHONPATH=/tmp/ref16:. python tests/test_fixed_seed_losses.py --write --store``. If a change
is *meant* to change the numbers, add it to ``CHANGED`` and say why in the commit message.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from tests.conftest import TINY_SYNTHETIC, make_tiny_synthetic
from tests.reference import cpu_fingerprint, dcpi_source, out_path, reference_tree, run_reference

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
    from dcpi.losses import LossConfig

    # c93a79c's defaults: the paper's routing and the mean over valid pixels (today's defaults are
    # the release's routing and Monodepth2's mean over all pixels, issue #14)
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


def references(tmp: Path) -> list[tuple[str, dict]]:
    """``[(label, {"set", "values", ...})]``: the live run of c93a79c where git has it, else the stored ones."""
    if reference_tree() is not None:
        return [("c93a79c run live on this CPU", run_reference(Path(__file__), tmp / "fixed_seed.json"))]
    return [(f"stored values written on {r['cpu']}", r) for r in json.loads(STORED.read_text())["references"]]


def differences(got: dict[str, float], want: dict[str, float]) -> dict:
    """Keys missing on either side, and values outside ``REL`` (``CHANGED``'s tolerance where given)."""
    if sorted(got) != sorted(want):
        return {"keys": sorted(set(got) ^ set(want))}
    return {k: (got[k], w) for k, w in want.items() if not math.isclose(got[k], w, rel_tol=CHANGED.get(k, REL),
                                                                          abs_tol=1e-12)}


def test_fixed_seed_fast_dev_run_gives_the_reference_losses(tiny_synthetic, tmp_path):
    refs = references(tmp_path)
    got = run(tiny_synthetic)
    report = {}
    for label, ref in refs:
        assert ref["set"] == TINY_SYNTHETIC, label
        # the run exercises every CPG term (a zero here would make the comparison vacuous)
        for term in ("photometric", "cgdc", "dpc", "bsca"):
            assert ref["values"][f"train/{term}@1"] > 0, (label, term)
        report[label] = differences(got, ref["values"])
        if not report[label]:
            return
    raise AssertionError(f"losses changed (got, reference): {report}")


def test_the_differences_are_caught():
    stored = json.loads(STORED.read_text())["references"][0]["values"]
    assert not differences(stored, stored)
    moved = dict(stored, **{"train/cgdc@1": stored["train/cgdc@1"] * (1 + 2 * REL)})
    assert list(differences(moved, stored)) == ["train/cgdc@1"]
    assert differences({k: v for k, v in stored.items() if k != "test/all/abs_rel"}, stored) == {"keys": ["test/all/abs_rel"]}


if __name__ == "__main__":  # python tests/test_fixed_seed_losses.py --write [--out PATH] [--store]
    import tempfile

    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_fixed_seed_losses.py --write [--out PATH] [--store]")
    with tempfile.TemporaryDirectory() as tmp:
        values = run(make_tiny_synthetic(Path(tmp) / "set"))
    data = {"set": TINY_SYNTHETIC, "values": values, "source": dcpi_source(), "cpu": cpu_fingerprint()}
    out = out_path(sys.argv, Path(tempfile.mkdtemp()) / "fixed_seed_losses.json")
    out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {len(values)} values to {out}")
    if "--store" in sys.argv:  # add to the stored values, replacing those of the same CPU
        refs = [r for r in json.loads(STORED.read_text())["references"] if r["cpu"] != data["cpu"]]
        STORED.write_text(json.dumps({"references": refs + [data]}, indent=1) + "\n")
        print(f"stored in {STORED}: {len(refs) + 1} references")
