"""The reference maths, computed live on the machine that runs the tests.

Two tests pin our numbers to the code of commit ``c93a79c`` (before the refactoring of issue 16
and the speed work of issue 17): ``test_loss_equality`` (loss values and gradients within 1e-6
relative) and ``test_fixed_seed_losses`` (a fixed-seed ``fast_dev_run`` within 1e-5). float32
reductions, ``grid_sample`` and oneDNN's convolutions round differently on different CPUs (an
AVX2 AMD EPYC and the earlier sessions' machine differ by ~4e-6 on the loss), so a reference
written on one CPU does not hold at 1e-6 on another even when the maths is the same.

So the reference is computed where the test runs: ``c93a79c``'s ``dcpi`` package is unpacked
from git (``git archive``) into a temporary folder and the test's own ``--write`` entry point is
run in a subprocess with that package first on ``PYTHONPATH``. Both sides then run on the same
CPU, with the same torch and thread count, and differ only by the code under test.

Where git or the commit is not available (an export without history), the tests fall back to
the stored references in ``tests/data``: one per CPU they were written on (fingerprint in each).
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tarfile
import tempfile
from functools import cache
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REF_COMMIT = "c93a79c"


def cpu_fingerprint() -> dict:
    """What decides float32 rounding here: CPU model, torch's kernel ISA, torch and thread count."""
    import torch

    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
            "threads": torch.get_num_threads()}


@cache
def reference_tree(commit: str = REF_COMMIT) -> Path | None:
    """``dcpi/`` of ``commit`` unpacked into a temporary folder (removed at exit), or None when
    this checkout has no git history holding it."""
    try:
        blob = subprocess.run(["git", "archive", "--format=tar", commit, "dcpi"], cwd=ROOT, capture_output=True,
                              check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    tree = Path(tempfile.mkdtemp(prefix=f"dcpi-ref-{commit}-"))
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(tree, filter="data")
    import atexit

    atexit.register(shutil.rmtree, tree, ignore_errors=True)
    return tree


def run_reference(script: Path, out: Path, *args: str, timeout: float = 900) -> dict:
    """Run ``script --write --out OUT *args`` with the reference ``dcpi`` first on the path (the
    repository root after it, for ``tests.*``); return the JSON it wrote. Raises with the
    subprocess's output when it fails."""
    tree = reference_tree()
    if tree is None:
        raise RuntimeError(f"commit {REF_COMMIT} is not in this checkout's git history")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), str(ROOT)]))
    proc = subprocess.run([sys.executable, str(script), "--write", "--out", str(out), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"the reference run of {script.name} at {REF_COMMIT} failed:\n{proc.stdout[-3000:]}"
                           f"\n{proc.stderr[-3000:]}")
    data = json.loads(out.read_text())
    if f"dcpi-ref-{REF_COMMIT}" not in data.get("source", ""):
        raise RuntimeError(f"the reference run of {script.name} did not import dcpi from {tree}: {data.get('source')}")
    return data


def out_path(argv: list[str], default: Path) -> Path:
    """The ``--out PATH`` of a ``--write`` entry point, or ``default``."""
    return Path(argv[argv.index("--out") + 1]) if "--out" in argv else default


def dcpi_source() -> str:
    """Where ``dcpi`` was imported from, recorded in every written reference."""
    import dcpi

    return str(Path(dcpi.__file__).resolve().parent)
