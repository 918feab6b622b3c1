"""Shared fixtures and helpers of the test suite.

* ``tiny_synthetic``: one session-scoped tiny synthetic set (1+1+1 scenes of 5 frames at
  64x128, generator seed 0), generated once per test run. Tests that modify a set copy it first.
* ``module_tmp``: ``mktemp`` for a module's large outputs; what it made is deleted when the
  module ends.
* ``synthetic_cli_args``: the command-line arguments that point ``configs/synthetic.yaml`` at a
  set and a log folder with no workers and batch 2.
* ``kitti_root``: a module-scoped tiny KITTI raw tree (``tests.datatrees.make_kitti``; read-only).
* ``flow_sets``: (flow set, depth set): a synthetic flow set generated for ``tiny_synthetic``
  (``tests.flowsets``), one per test module.
* ``autocast_scene``, ``bf16_autocast``: the analytic scene and the CPU bf16 autocast of the
  mixed-precision tests (``tests/test_robustness_*.py``).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC_CONFIG = str(ROOT / "configs" / "synthetic.yaml")
#: the parameters of the session's tiny synthetic set (``dcpi.data.synthetic.generate``)
TINY_SYNTHETIC = dict(scenes=1, val_scenes=1, test_scenes=1, frames=5, height=64, width=128, seed=0)


def make_tiny_synthetic(out: Path) -> Path:
    """Generate the tiny synthetic set at ``out`` (a new folder)."""
    from dcpi.data import synthetic

    synthetic.generate(out, progress=False, **TINY_SYNTHETIC)
    return out


def synthetic_data_args(root: str | Path, batch_size: int = 2) -> list[str]:
    """``--data.init_args...`` for the synthetic config on ``root``: no workers, small batches, the
    set's stored size and whatever texture contrast it was made with (the config's main-job set is
    64x224 at contrast 3; the tests' sets are smaller and of the default contrast)."""
    return ["--data.init_args.data_root", str(root), "--data.init_args.num_workers", "0",
            "--data.init_args.batch_size", str(batch_size), "--data.init_args.height", "null",
            "--data.init_args.width", "null", "--data.init_args.texture_contrast", "null"]


def synthetic_cli_args(root: str | Path, logdir: str | Path, batch_size: int = 2) -> list[str]:
    """``--config configs/synthetic.yaml`` on ``root``, logging (and checkpointing) into ``logdir``."""
    return ["--config", SYNTHETIC_CONFIG, *synthetic_data_args(root, batch_size),
            "--trainer.default_root_dir", str(logdir), "--trainer.logger.init_args.save_dir", str(logdir)]


@pytest.fixture(scope="session")
def tiny_synthetic(tmp_path_factory) -> Path:
    """The session's tiny synthetic set (read-only: copy it before changing a file)."""
    return make_tiny_synthetic(tmp_path_factory.mktemp("tiny_synthetic") / "set")


@pytest.fixture(scope="module")
def module_tmp(tmp_path_factory):
    """``module_tmp(name)``: a new folder (``tmp_path_factory.mktemp``) for a module-scoped
    fixture's outputs, deleted with everything in it when the module ends. The trained fixtures
    write checkpoints of 322-411 MB; kept until the session ended they filled the CI's disk
    (9.5-14 GB), deleted per module the suite peaks at about 3.3 GB."""
    made: list[Path] = []

    def make(name: str) -> Path:
        made.append(tmp_path_factory.mktemp(name))
        return made[-1]

    yield make
    for d in made:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(autouse=True)
def _two_torch_threads():
    """Every test starts with 2 torch threads and cannot leak another count into the next: the
    stored-value tests (test_fixed_seed_losses, test_loss_equality) were written with 2, and a
    parallel reduction's rounding depends on the thread count."""
    import torch

    torch.set_num_threads(2)
    yield
    torch.set_num_threads(2)


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    """A tiny KITTI raw tree (``tests.datatrees.make_kitti``), one per test module (read-only)."""
    from tests.datatrees import make_kitti

    return make_kitti(tmp_path_factory.mktemp("kitti"))


def bf16_autocast():
    """CPU autocast to bfloat16: the mixed precision of the robustness tests."""
    import torch

    return torch.autocast("cpu", dtype=torch.bfloat16)


def float32_term_mismatches(ref: dict, out: dict, rel: float, abs_: float, digits: int) -> dict:
    """The loss and each term of ``out`` (a mixed-precision run) that is not a finite float32 or
    differs from ``ref`` (the float32 run) by more than ``rel * |ref| + abs_``: {name: why}."""
    import torch

    bad = {}
    for k in ("loss", *ref["terms"]):
        r = ref["loss"] if k == "loss" else ref["terms"][k]
        v = out["loss"] if k == "loss" else out["terms"][k]
        if v.dtype != torch.float32 or not torch.isfinite(v):
            bad[k] = f"{v.dtype} {v.item()}"
        elif abs(v.item() - r.item()) > rel * abs(r.item()) + abs_:
            bad[k] = f"{v.item():.{digits}g} vs float32 {r.item():.{digits}g}"
    return bad


@pytest.fixture(scope="module")
def autocast_scene() -> dict:
    """The analytic scene of the mixed-precision tests (``tests.analytic.make_scene``: 2 samples at
    64x96, a small forward motion with rotation), one per test module."""
    from tests.analytic import make_scene

    return make_scene(B=2, H=64, W=96, t=(0.05, 0.02, -0.4), rot=(0.01, 0.02, -0.01))


@pytest.fixture(scope="module")
def flow_sets(tiny_synthetic, module_tmp) -> tuple[Path, Path]:
    """(flow set, depth set): the session's tiny synthetic set as the depth set (seed 0) and a flow
    set of seed 1 generated for it (``tests.flowsets.FLOW_SET``)."""
    from tests.flowsets import make_flow_set

    return make_flow_set(module_tmp("flow_set") / "flow", tiny_synthetic), tiny_synthetic
