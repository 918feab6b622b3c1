"""Scale-out (issue 10): DDP on the CPU (2 processes, gloo), SIGKILL + ``--ckpt_path last``
resume, and run-to-run determinism, all through ``cli.py`` on a tiny synthetic set.

Every run goes through ``scaleout_probe.py`` (written to a temporary folder): it is ``cli.py``'s
``main`` plus a ``Probe`` callback (``--trainer.callbacks+=scaleout_probe.Probe``) that appends
JSON lines per rank: every training step (global step, epoch, loss, the CPG/DPC schedule), parameter
checksums of the three networks at train start and at every epoch end, and the (synced)
validation metrics. DDP runs are subprocesses, because Lightning's ``ddp`` launcher re-executes
``sys.argv`` for the other ranks.

Sizes: 4 training and 4 validation samples (one scene of 6 frames, frame ids [0,-1,1]) at
64x128, so that 2 ranks split both sets evenly: a ``DistributedSampler`` (the training loader's
``EpochSampler`` is one, and Lightning puts one under the validation loader) pads a set
whose size is not a multiple of the world size by repeating samples, which would bias the synced
epoch metrics.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.conftest import synthetic_data_args

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "synthetic.yaml")
TIMEOUT = 300

PROBE = r'''
import json, os, sys, time
from pathlib import Path

import torch
from lightning.pytorch.callbacks import Callback


def _f(v):
    return float(v.detach().cpu()) if torch.is_tensor(v) else float(v)


def _sums(pl_module):
    out = {}
    for name in ("depth_net", "pose_net", "flow_net"):
        net = getattr(pl_module, name, None)
        ps = list(net.parameters()) if net is not None else []
        out[name] = float(sum(p.detach().double().sum() for p in ps)) if ps else None
    return out


class Probe(Callback):
    """Records the run as JSON lines in OUT/rank<r>.jsonl; hang_at_step > 0 stops (sleeps) at the
    start of the first batch with global_step >= hang_at_step, after the checkpoints of the
    previous step are on disk, so that the test can SIGKILL it mid-epoch."""

    def __init__(self, out: str, hang_at_step: int = 0):
        self.out = Path(out)
        self.hang_at_step = int(hang_at_step)

    def _write(self, trainer, rec):
        rec["rank"] = trainer.global_rank
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / f"rank{trainer.global_rank}.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")

    def on_train_start(self, trainer, pl_module):
        self._write(trainer, {"event": "train_start", "step": trainer.global_step,
                              "epoch": trainer.current_epoch, "sums": _sums(pl_module),
                              "strategy": type(trainer.strategy).__name__,
                              "world_size": trainer.world_size})

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if self.hang_at_step and trainer.global_step >= self.hang_at_step:
            self._write(trainer, {"event": "hang", "step": trainer.global_step,
                                  "epoch": trainer.current_epoch, "batch_idx": batch_idx, "pid": os.getpid()})
            time.sleep(600)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        cpg, dpc = pl_module.schedule()
        self._write(trainer, {"event": "step", "step": trainer.global_step, "epoch": trainer.current_epoch,
                              "batch_idx": batch_idx, "loss": _f(outputs["loss"]), "cpg": cpg, "dpc": dpc,
                              "index": [int(i) for i in batch["index"].tolist()]})

    def on_train_epoch_end(self, trainer, pl_module):
        self._write(trainer, {"event": "epoch_end", "step": trainer.global_step,
                              "epoch": trainer.current_epoch, "sums": _sums(pl_module)})

    def on_validation_end(self, trainer, pl_module):
        if trainer.sanity_checking:
            return
        self._write(trainer, {"event": "val", "step": trainer.global_step, "epoch": trainer.current_epoch,
                              "metrics": {k: _f(v) for k, v in trainer.callback_metrics.items()
                                          if k.startswith("val")}})


if __name__ == "__main__":
    from dcpi.cli import main

    sys.exit(main(sys.argv[1:]))
'''


# ------------------------------------------------------------------------------------ helpers
@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    # not the session's tiny set (tests/conftest.py, 5 frames a scene): 6 frames give the 4 + 4
    # samples that 2 ranks split evenly (module docstring)
    from dcpi.data import synthetic

    out = tmp_path_factory.mktemp("syn") / "set"
    synthetic.generate(out, scenes=1, val_scenes=1, test_scenes=1, frames=6, height=64, width=128, progress=False)
    return out


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    d = tmp_path_factory.mktemp("probe")
    (d / "scaleout_probe.py").write_text(PROBE)
    return d / "scaleout_probe.py"


def _env(probe_py):
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(probe_py.parent), str(ROOT), env.get("PYTHONPATH", "")]))
    for k in ("MASTER_ADDR", "MASTER_PORT", "WORLD_SIZE", "RANK", "LOCAL_RANK", "NODE_RANK"):
        env.pop(k, None)  # the DDP launcher picks a free port itself
    return env


def base_args(root, logdir, out, batch=2, hang_at_step=0):
    cb = {"class_path": "scaleout_probe.Probe", "init_args": {"out": str(out), "hang_at_step": hang_at_step}}
    return [
        "--config", CONFIG,
        *synthetic_data_args(root, batch),
        # the untrained PoseNet's ~0 translation, not the main job's forward prior: with the prior,
        # the 2-step checkpoint's DPC mask is empty on the tiny set (val/dpc 0), and these tests
        # need every loss non-zero to tell a synced metric from rank 0's own
        '--model.init_args.pose_net={"class_path": "dcpi.models.PoseNet", "init_args": {"init_translation": null}}',
        "--trainer.default_root_dir", str(logdir),
        "--trainer.logger", "lightning.pytorch.loggers.CSVLogger",
        "--trainer.logger.init_args.save_dir", str(logdir),
        "--trainer.logger.init_args.version", "0",
        "--trainer.num_sanity_val_steps", "0",
        "--test_after_fit", "false",
        f"--trainer.callbacks+={json.dumps(cb)}",
    ]


def run_probe(probe_py, args, timeout=TIMEOUT):
    return subprocess.run([sys.executable, str(probe_py), *args], cwd=str(ROOT), env=_env(probe_py),
                          capture_output=True, text=True, timeout=timeout)


def check(proc):
    assert proc.returncode == 0, f"rc={proc.returncode}\n{(proc.stdout + proc.stderr)[-6000:]}"


def records(out, rank=0):
    p = Path(out) / f"rank{rank}.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else []


def events(recs, kind):
    return [r for r in recs if r["event"] == kind]


def _load_cli():
    from dcpi import cli

    return cli


DDP = ["--trainer.accelerator", "cpu", "--trainer.devices", "2"]

# switch combinations: model overrides and the strategy the README recommends for them
SWITCHES = {
    # BSCA trains the flow net, which the warm-up epoch does not run: its parameters get no
    # gradient in epoch 0, so DDP must look for unused parameters
    "all_on": ({}, "ddp_find_unused_parameters_true"),
    # no warm-up: the flow net is used from the first step, plain DDP works with BSCA on
    "all_on_no_warmup": ({"schedule.cpg_warmup_epochs": 0, "schedule.dpc_start_epoch": 0}, "ddp"),
    # BSCA off: the flow net is frozen (requires_grad False), which DDP ignores
    "bsca_off": ({"loss.bsca": False}, "ddp"),
    "all_off": ({"loss.cgdc": False, "loss.dpc": False, "loss.bsca": False}, "ddp"),
}
@pytest.fixture(scope="module")
def ddp_fit(tiny_root, probe, module_tmp):
    """``ddp_fit(name)``: a 2-epoch, 2-process DDP fit (1 step of batch 1 per rank and epoch),
    cached per switch set for the module (its 411 MB of checkpoints are deleted after it)."""
    runs: dict = {}

    def fit(name):
        if name in runs:
            return runs[name]
        model, strategy = SWITCHES[name]
        d = module_tmp(f"ddp_{name}")
        args = ["fit", *base_args(tiny_root, d / "logs", d / "probe", batch=1), *DDP,
                "--trainer.strategy", strategy, "--trainer.max_epochs", "2",
                "--trainer.limit_train_batches", "1", "--trainer.limit_val_batches", "1"]
        for k, v in model.items():
            args += [f"--model.init_args.{k}", json.dumps(v)]
        check(run_probe(probe, args))
        runs[name] = {"dir": d, "probe": d / "probe",
                      "ckpt": d / "logs" / "synthetic" / "version_0" / "checkpoints" / "last.ckpt"}
        return runs[name]

    return fit


# ------------------------------------------------------------------------------------ 1. DDP
@pytest.mark.slow
@pytest.mark.parametrize("name", list(SWITCHES))
def test_ddp_two_epochs_every_switch_combination(name, ddp_fit):
    model, strategy = SWITCHES[name]
    run = ddp_fit(name)
    r0, r1 = records(run["probe"], 0), records(run["probe"], 1)
    start = events(r0, "train_start")[0]
    assert start["world_size"] == 2 and start["strategy"] == "DDPStrategy"
    steps = events(r0, "step")
    assert [(s["step"], s["epoch"]) for s in steps] == [(1, 0), (2, 1)]
    warm = model.get("schedule.cpg_warmup_epochs", 1)
    assert [s["cpg"] for s in steps] == [warm <= 0, True]
    # each rank got its own half of the data (DistributedSampler, even split)
    assert not set(steps[0]["index"]) & set(events(r1, "step")[0]["index"])
    # DDP keeps the replicas identical: parameter checksums agree on both ranks at every epoch end
    for e0, e1 in zip(events(r0, "epoch_end"), events(r1, "epoch_end"), strict=True):
        for net in ("depth_net", "pose_net", "flow_net"):
            assert e0["sums"][net] == pytest.approx(e1["sums"][net], rel=1e-6, abs=1e-6), (net, e0["epoch"])
    f_start = start["sums"]["flow_net"]
    f_e0, f_e1 = (e["sums"]["flow_net"] for e in events(r0, "epoch_end"))
    bsca = model.get("loss.bsca", True)
    if not bsca:
        assert f_start == f_e0 == f_e1  # frozen
    elif warm > 0:
        # warm-up: the refiner is not run, gets no gradient (grad None, AdamW skips it: no weight
        # decay either), exactly as in a 1-process run; then L_b trains it
        assert f_e0 == f_start and f_e1 != f_e0
    else:
        assert f_e0 != f_start
    # the validation metrics are synced (sync_dist): the same value on both ranks
    v0, v1 = events(r0, "val")[-1]["metrics"], events(r1, "val")[-1]["metrics"]
    assert v0.keys() == v1.keys() and "val/abs_rel" in v0
    for k in v0:
        assert v0[k] == pytest.approx(v1[k], rel=1e-6, abs=1e-9), k
    assert run["ckpt"].exists()


@pytest.mark.slow
def test_plain_ddp_with_bsca_in_warmup_reports_unused_parameters(tiny_root, probe, tmp_path):
    """The finding behind SWITCHES['all_on']: with BSCA on and a warm-up epoch, DDP with
    find_unused_parameters=False stops at the first step after a warm-up step, because the flow
    refiner's parameters took no part in the loss. (An explicit DDPStrategy keeps this test
    meaningful should the CLI ever map the string "ddp" to the find-unused variant.)"""
    strategy = {"class_path": "lightning.pytorch.strategies.DDPStrategy",
                "init_args": {"find_unused_parameters": False}}
    args = ["fit", *base_args(tiny_root, tmp_path / "logs", tmp_path / "probe", batch=1), *DDP,
            "--trainer.strategy", json.dumps(strategy), "--trainer.max_epochs", "2",
            "--trainer.limit_train_batches", "1", "--trainer.limit_val_batches", "1"]
    proc = run_probe(probe, args)
    assert proc.returncode != 0
    assert "parameters that were not used in producing the loss" in proc.stdout + proc.stderr
    # it fails at the second step (epoch 1), after the warm-up step of epoch 0 ran
    assert [s["step"] for s in events(records(tmp_path / "probe"), "step")] == [1]


@pytest.mark.slow
def test_ddp_validation_metrics_equal_one_process(tiny_root, probe, ddp_fit, tmp_path, monkeypatch):
    """Validate one checkpoint (trained without warm-up, so CGDC, DPC and BSCA are all on at
    epoch 0) on the 4 validation samples: 2 processes x batch 1 (a subprocess), and in this
    process 1 x batch 1 and 1 x batch 2 (the same global batch per step as the 2-process run)."""
    ckpt = ddp_fit("all_on_no_warmup")["ckpt"]
    monkeypatch.syspath_prepend(str(probe.parent))
    cli = _load_cli()
    got = {}
    for tag, vb in (("2x1", 1), ("1x1", 1), ("1x2", 2)):
        out = tmp_path / tag
        args = ["validate", *base_args(tiny_root, out / "logs", out / "probe"), "--ckpt_path", str(ckpt),
                "--data.init_args.val_batch_size", str(vb), "--trainer.limit_val_batches", "1.0"]
        if tag == "2x1":
            check(run_probe(probe, [*args, *DDP, "--trainer.strategy", "ddp"]))
        else:
            assert cli.main(args) == 0
        got[tag] = events(records(out / "probe"), "val")[-1]["metrics"]
    two, one, one_b2 = got["2x1"], got["1x1"], got["1x2"]
    assert two["val/cgdc"] > 0 and two["val/dpc"] > 0 and two["val/bsca"] > 0 and two["val/abs_rel"] > 0
    # Tolerance, "2 pixels": 2 processes and 1 process run their convolutions with other thread
    # counts, so float32 sums round differently and a pixel at a tie of a mask comparison may
    # flip (observed once: valid_automask off by 1 of the 4 x 64 x 128 = 32768 pixels, and
    # once val/photometric off by 2.3e-5 relative, i.e. about one auto-mask pixel of ~16k).
    # A valid fraction may then move by 2/32768; a mean by 2e-4 relative. A metric that were
    # not synced would be the mean of rank 0's 2 samples instead of all 4.
    n_px = 4 * 64 * 128

    def tol(k):
        return dict(rel=0, abs=2 / n_px) if k.startswith("val/valid_") else dict(rel=2e-4, abs=1e-8)

    # same per-step batches (1 sample): the synced epoch means equal the 1-process ones up to
    # that rounding (observed: bit-identical in most runs)
    assert two.keys() == one.keys() == one_b2.keys()
    for k in one:
        assert two[k] == pytest.approx(one[k], **tol(k)), k
    # same global batch (2 samples per step): the per-sample means (abs_rel, smoothness, valid
    # fractions) agree as well. The masked-mean losses (photometric, cgdc, dpc, bsca) do not: a
    # batch of 2 weights its samples by their valid-pixel counts, two batches of 1 weight them
    # equally (observed: cgdc -5%, bsca x2, its mask being sparse). That is the batch
    # composition, as when the batch size changes on one device, not the syncing.
    per_sample = [k for k in one_b2 if k in ("val/abs_rel", "val/smoothness") or k.startswith("val/valid_")]
    assert len(per_sample) >= 6
    # batch 1 and batch 2 convolutions round differently as well: the same "2 pixels" tolerance
    for k in per_sample:
        assert two[k] == pytest.approx(one_b2[k], **tol(k)), k


@pytest.mark.slow
def test_ddp_test_command_matches_one_process(probe, tiny_synthetic, tmp_path):
    """``cli.py test`` on 2 processes equals 1 process, on a test set of 5 images (odd: the
    DistributedSampler pads it to 6 by repeating one). Also what ``fit`` with
    ``test_after_fit: true`` (configs/synthetic.yaml) runs at its end."""
    from dcpi.models import ResNet18DepthNet

    root = tiny_synthetic  # tests/conftest.py: a test scene of 5 frames; `test` only reads it
    # `test` scores a given network only (never an untrained one): the same random weights for both
    torch.manual_seed(0)
    weights = tmp_path / "depth_net.pt"
    torch.save(ResNet18DepthNet().state_dict(), weights)
    got = {}
    for tag, extra in (("1", []), ("2", [*DDP, "--trainer.strategy", "ddp"])):
        out = tmp_path / tag
        args = ["test", "--config", CONFIG, *synthetic_data_args(root), "--trainer.default_root_dir", str(out),
                "--trainer.logger.init_args.save_dir", str(out),
                "--model.init_args.depth_net.init_args.weights_path", str(weights), *extra]
        if extra:
            check(run_probe(probe, args))
        else:
            assert _load_cli().main(args) == 0
        got[tag] = json.loads(next(out.rglob("metrics.json")).read_text())
    assert got["1"]["num_images"]["all"] == 5
    assert got["2"]["num_images"] == got["1"]["num_images"]
    assert got["2"]["regions"]["all"]["abs_rel"] == pytest.approx(got["1"]["regions"]["all"]["abs_rel"], rel=1e-6)


# ------------------------------------------------------------------------------------ 2. resume
def _fit_args(root, d, hang_at_step=0):
    # 3 epochs of 2 steps (batch 2): warm-up in epoch 0, CGDC+BSCA from epoch 1, DPC from
    # epoch 2 (set explicitly: the release's rule e > 2N/3 would never reach it in 3 epochs); an
    # extra DCPICheckpoint saves every 3 steps, i.e. in the middle of epoch 1 (the default
    # DCPICheckpoint, which saves at validation end, stays in the list: LightningCLI appends its
    # trainer_defaults callbacks to --trainer.callbacks)
    every = {"class_path": "dcpi.callbacks.DCPICheckpoint", "init_args": {"every_n_train_steps": 3}}
    args = ["fit", *base_args(root, d / "logs", d / "probe", batch=2, hang_at_step=hang_at_step),
            "--trainer.max_epochs", "3", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1",
            "--model.init_args.schedule.dpc_start_epoch", "2", f"--trainer.callbacks+={json.dumps(every)}"]
    return args


def kill_and_resume(root, probe, tmp_path):
    """An uninterrupted reference run; a run SIGKILLed mid-epoch 1, just after its step-3
    checkpoint; its resume with ``--ckpt_path last``. Returns (reference, killed, resumed) records."""
    ref_dir, run_dir = tmp_path / "ref", tmp_path / "run"
    check(run_probe(probe, _fit_args(root, ref_dir)))
    proc = subprocess.Popen([sys.executable, str(probe), *_fit_args(root, run_dir, 3)],
                            cwd=str(ROOT), env=_env(probe), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + TIMEOUT
        while not events(records(run_dir / "probe"), "hang"):  # at the start of step 4
            assert proc.poll() is None, f"the run ended (rc={proc.returncode}) before step 3"
            assert time.time() < deadline, "no checkpoint at step 3 in time"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=60) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    # "last" = the newest last*.ckpt of the checkpoint callbacks' folder: with two DCPICheckpoints
    # in one folder the default one writes last.ckpt (at validation end, step 2) and the
    # every-3-steps one last-v1.ckpt (step 3, saved in on_train_batch_end)
    ckdir = run_dir / "logs" / "synthetic" / "version_0" / "checkpoints"
    newest = max(ckdir.glob("last*.ckpt"), key=lambda p: p.stat().st_mtime)
    last = torch.load(newest, map_location="cpu", weights_only=False)
    assert last["global_step"] == 3 and last["epoch"] == 1
    progress = last["loops"]["fit_loop"]["epoch_loop.batch_progress"]
    assert progress["current"]["processed"] == 1 and not progress["is_last_batch"]  # mid-epoch
    killed = records(run_dir / "probe")
    # resume: the same log directory (logger version 0), so "last" resolves to that checkpoint
    proc = run_probe(probe, [*_fit_args(root, run_dir), "--ckpt_path", "last"])
    check(proc)
    # the training loader is stateful: Lightning restores it and does not warn
    assert "dataloader is not resumable" not in proc.stdout + proc.stderr
    assert last["loops"]["fit_loop"]["state_dict"]["combined_loader"] == \
        [{"seed": 0, "epoch": 1, "batches": 1, "batch_size": 2, "world_size": 1}]
    resumed = records(run_dir / "probe")[len(killed):]
    ref = records(ref_dir / "probe")

    # (determinism, num_workers=0) the killed run repeats the reference up to the kill
    assert [s["step"] for s in events(killed, "step")] == [1, 2, 3]
    assert events(killed, "step") == events(ref, "step")[:3]
    # the resumed run continues at step 4 = epoch 1, batch 1, from the checkpoint's weights
    assert events(resumed, "train_start")[0]["step"] == 3
    state = last["state_dict"]
    want = float(sum(v.double().sum() for k, v in state.items()
                     if k.startswith("depth_net.") and v.dtype.is_floating_point and "running" not in k
                     and "num_batches" not in k))
    got = events(resumed, "train_start")[0]["sums"]["depth_net"]
    assert got == pytest.approx(want, rel=1e-9)
    steps = events(resumed, "step")
    assert [(s["step"], s["epoch"], s["batch_idx"]) for s in steps] == [(4, 1, 1), (5, 2, 0), (6, 2, 1)]
    # the loss schedule follows the restored epoch: CPG on in epochs 1 and 2, DPC only in epoch 2
    assert [(s["cpg"], s["dpc"]) for s in steps] == [(True, False), (True, True), (True, True)]
    assert [(s["cpg"], s["dpc"]) for s in events(ref, "step")] == \
        [(False, False)] * 2 + [(True, False)] * 2 + [(True, True)] * 2
    fin_ref, fin = events(ref, "val")[-1], events(resumed, "val")[-1]
    assert fin_ref["step"] == fin["step"] == 6 and fin_ref["epoch"] == fin["epoch"] == 2
    return ref, resumed


FINAL = ("val/loss", "val/photometric", "val/cgdc", "val/dpc", "val/bsca", "val/abs_rel")


@pytest.mark.slow
def test_sigkill_mid_epoch_resume_matches_uninterrupted(tiny_root, probe, tmp_path):
    """The stock SyntheticDataModule: besides step, epoch, batch index, weights and the loss
    schedule (kill_and_resume), the resumed run sees the batches of the uninterrupted one (its
    train loader is keyed by (seed, epoch, index) and checkpointed, dcpi.data.datamodules):
    per-step losses and the final validation metrics within 1% (observed: identical)."""
    ref, resumed = kill_and_resume(tiny_root, probe, tmp_path)
    ref_steps = events(ref, "step")[3:]
    steps = events(resumed, "step")
    assert [s["index"] for s in steps] == [s["index"] for s in ref_steps]
    for s, r in zip(steps, ref_steps, strict=True):
        assert s["loss"] == pytest.approx(r["loss"], rel=0.01)
    for k in FINAL:
        got, want = events(resumed, "val")[-1]["metrics"][k], events(ref, "val")[-1]["metrics"][k]
        assert torch.isfinite(torch.tensor(got)), k
        assert got == pytest.approx(want, rel=0.01, abs=1e-6), k


def test_last_ckpt_is_the_latest_state_when_the_metric_does_not_improve(tiny_root, tmp_path):
    """``--ckpt_path last`` must resume from the latest state, not from the best one: monitor
    ``epoch`` (mode min), so that no epoch after the first is ever a new best."""
    cli = _load_cli()
    ck = tmp_path / "ck"
    cb = {"class_path": "dcpi.callbacks.DCPICheckpoint", "init_args": {"monitor": "epoch", "dirpath": str(ck)}}
    assert cli.main(["fit", "--config", CONFIG, *synthetic_data_args(tiny_root),
                     "--trainer.default_root_dir", str(tmp_path),
                     "--trainer.logger", "lightning.pytorch.loggers.CSVLogger",
                     "--trainer.logger.init_args.save_dir", str(tmp_path),
                     "--trainer.max_epochs", "2", "--trainer.limit_train_batches", "1",
                     "--trainer.limit_val_batches", "1", "--trainer.num_sanity_val_steps", "0",
                     "--test_after_fit", "false", f"--trainer.callbacks+={json.dumps(cb)}"]) == 0
    last = torch.load(ck / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["global_step"] == 2  # fails: 1, the state after epoch 0


# ------------------------------------------------------------------------------------ 3. determinism
@pytest.mark.slow
def test_two_identical_runs_give_identical_losses_with_workers(tiny_root, probe, tmp_path):
    """seed_everything (LightningCLI seeds with workers=True) + the DataModules' worker_init_fn:
    with 2 loader workers the first 3 steps (epoch 0 = warm-up, then epoch 1 with CGDC and BSCA)
    of two identical runs are bit-identical. (num_workers=0 is checked by kill_and_resume: the
    killed run repeats the reference run step for step.)"""
    runs = []
    for i in range(2):
        d = tmp_path / f"run{i}"
        args = ["fit", *base_args(tiny_root, d / "logs", d / "probe", batch=2), "--trainer.max_steps", "3",
                "--trainer.max_epochs", "2", "--trainer.limit_val_batches", "0",
                "--data.init_args.num_workers", "2"]
        check(run_probe(probe, args))
        steps = events(records(d / "probe"), "step")
        assert [s["step"] for s in steps] == [1, 2, 3]
        runs.append([(s["loss"], s["index"], s["cpg"]) for s in steps])
    assert runs[0] == runs[1]
    assert [c for _, _, c in runs[0]] == [False, False, True]
    assert len({v for v, _, _ in runs[0]}) == 3  # not trivially constant
