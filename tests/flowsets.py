"""The synthetic flow set of the flow tests (``tests/test_flow_data.py``, ``tests/test_flow_training.py``):
its generation parameters, and its DataModule as the tests read it. The set itself is the
``flow_sets`` fixture of ``tests/conftest.py``."""
from __future__ import annotations

from pathlib import Path

from dcpi.flow import SyntheticFlowDataModule

#: the flow set's generation parameters: seed 1 (the depth set's is 0), 2 + 1 scenes of 5 frames
FLOW_SET = dict(gen_seed=1, scenes=2, val_scenes=1, frames=5)


def make_flow_set(root: Path, depth_root: Path) -> Path:
    """Generate the flow set at ``root`` for the depth set at ``depth_root``."""
    SyntheticFlowDataModule(str(root), str(depth_root), generate=True, num_workers=0, **FLOW_SET).prepare_data()
    return root


def flow_dm(flow_sets: tuple[Path, Path], **kw) -> SyntheticFlowDataModule:
    """The DataModule of ``flow_sets`` = (flow set, depth set): no workers, batch 2, validation batch 4,
    ``kw`` on top."""
    root, depth = flow_sets
    args = dict(FLOW_SET, num_workers=0, batch_size=2, val_batch_size=4)
    args.update(kw)
    return SyntheticFlowDataModule(str(root), str(depth), **args)
